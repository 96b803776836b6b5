"""The global index of window starts that the CALVIN and LIBERO readers share.

Frames are grouped in segments (CALVIN episodes, LIBERO demos); a window of `action_chunk`
frames may start wherever it fits inside its segment. Window index i runs over all valid
starts of all segments in order, which is what PlayBatchSampler draws from.
"""

from __future__ import annotations

import numpy as np


class WindowIndex:
    """len_vis / vis_start / len_lang over segments. A reader calls `_index_windows` with each
    segment's first frame and its number of valid starts, and sets `lang_text`."""

    lang_text: list[str]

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
