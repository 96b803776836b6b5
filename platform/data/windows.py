"""The global index of window starts that the CALVIN and LIBERO readers share.

Frames are grouped in segments (CALVIN episodes, LIBERO demos); a window of `action_chunk`
frames may start wherever it fits inside its segment. Window index i runs over all valid
starts of all segments in order, which is what PlayBatchSampler draws from.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from .errors import DatasetError


class WindowIndex:
    """len_vis / vis_start / len_lang over segments. A reader calls `_index_windows` with each
    segment's first frame and its number of valid starts, and sets `lang_text`; where some or
    all language that the files promise yields no window, it says why in `lang_problem`
    (naming the file and key), which `check_language` turns into an error or a warning."""

    lang_text: list[str]
    lang_problem: str = ""

    def _index_windows(self, seg_starts: np.ndarray, n_win: np.ndarray) -> None:
        """Record each segment's first frame and count of valid window starts."""
        self._seg_starts = np.asarray(seg_starts, dtype=np.int64)
        self._win_cum = np.concatenate([[0], np.cumsum(n_win)]).astype(np.int64)

    @property
    def len_vis(self) -> int:
        """Number of valid window starts over all segments."""
        return int(self._win_cum[-1])

    @property
    def len_lang(self) -> int:
        """Number of usable language annotations."""
        return len(self.lang_text)

    def __len__(self) -> int:
        return self.len_vis

    def vis_start(self, index: np.ndarray | int) -> np.ndarray:
        """Frame id of the index-th valid window start (0 <= index < len_vis), vectorised."""
        index = np.asarray(index, dtype=np.int64)
        if np.any((index < 0) | (index >= self.len_vis)):
            raise IndexError(f"vis index out of range [0, {self.len_vis})")
        seg = np.searchsorted(self._win_cum, index, side="right") - 1
        return self._seg_starts[seg] + (index - self._win_cum[seg])


def check_language(dataset: Any, batch_lang: int) -> None:
    """Stop when language windows are missing but training asks for them (`batch_lang` > 0);
    warn, naming the file, when `batch_lang` is 0 on purpose. Language never vanishes quietly."""
    problem = getattr(dataset, "lang_problem", "")  # optional for readers outside platform/data
    if dataset.len_lang == 0:
        problem = problem or f"{dataset!r}: no language annotations"
    if not problem:
        return
    if batch_lang > 0:
        what = "there are no language windows" if dataset.len_lang == 0 else "that language is lost"
        raise DatasetError(f"{problem}; so {what}, but train.batch_lang={batch_lang} trains on "
                           "language windows every step; fix the annotations, or set "
                           "train.batch_lang=0 to train without language on purpose")
    warnings.warn(f"{problem}: training without those language windows "
                  "(train.batch_lang=0)", stacklevel=2)
