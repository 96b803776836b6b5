"""The dataset error family and the two ways this project opens a user's `.npy` file.

Every reader raises `DatasetError` (or a subclass: CALVIN's and LIBERO's format errors) for a
file it cannot use, naming the file, the key and what was expected, instead of letting numpy,
zipfile or h5py answer with a traceback that names neither.

Pickles: CALVIN's own format stores Python dicts in `.npy` files (`auto_lang_ann.npy`,
`scene_info.npy`, `embeddings.npy`, docs/calvin.md, "auto_lang_ann.npy"), which numpy can
only read with `allow_pickle=True`, i.e. by running whatever the pickle says. `load_pickled_npy`
is the one place that reads such a file: only those file names, and an unpickler that builds
numpy arrays, numpy scalars and plain containers and refuses every other global.
"""

from __future__ import annotations

import importlib
import pickle
from pathlib import Path
from typing import Any

import numpy as np

# the only files of a dataset that may hold a pickle (CALVIN's layout)
PICKLED_FILES = ("auto_lang_ann.npy", "scene_info.npy", "embeddings.npy")
_ALLOWED_GLOBALS = {
    (mod, name)
    for core in ("numpy.core", "numpy._core")
    for mod, name in ((f"{core}.multiarray", "_reconstruct"), (f"{core}.multiarray", "scalar"),
                      (f"{core}.numeric", "_frombuffer"))
} | {("numpy", "ndarray"), ("numpy", "dtype"), ("builtins", "set"), ("builtins", "frozenset"),
     ("builtins", "complex"), ("collections", "OrderedDict")}


class DatasetError(ValueError):
    """A dataset file that cannot be used as it is (the message names the file and the key)."""


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """Builds numpy arrays, scalars and builtin containers; any other global is refused."""

    def find_class(self, module: str, name: str) -> Any:
        """The allowed global, else UnpicklingError naming it."""
        if (module, name) not in _ALLOWED_GLOBALS:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name} (only numpy arrays, "
                                         "numpy scalars and plain containers are allowed)")
        return getattr(importlib.import_module(module), name)


def load_npy(path: Path, expected: str) -> np.ndarray:
    """A plain (pickle-free) `.npy` array; DatasetError naming the file when it is unreadable."""
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, EOFError, OSError) as err:
        raise DatasetError(f"{path}: not a readable .npy file ({err}); expected {expected}") from err


def load_pickled_npy(path: Path, expected: str) -> Any:
    """The object in one of CALVIN's pickled `.npy` files (a 0-d object array is unwrapped)."""
    path = Path(path)
    if path.name not in PICKLED_FILES:
        raise DatasetError(f"{path}: refusing to unpickle a file that CALVIN's format does not "
                           f"store as a pickle (only {', '.join(PICKLED_FILES)})")
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            _, _, dtype = read_header(f)
            if dtype.hasobject:
                data = _NumpyOnlyUnpickler(f).load()
            else:
                f.seek(0)
                data = np.lib.format.read_array(f, allow_pickle=False)
    except (ValueError, EOFError, OSError, pickle.UnpicklingError, AttributeError,
            ImportError, IndexError, TypeError) as err:
        raise DatasetError(f"{path}: not a readable .npy file ({type(err).__name__}: {err}); "
                           f"expected {expected}") from err
    if isinstance(data, np.ndarray) and data.dtype == object and data.shape == ():
        data = data.item()
    return data
