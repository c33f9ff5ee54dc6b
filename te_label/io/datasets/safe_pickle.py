"""A pickle reader that resolves only the globals a dataset's files are known to need.

NAVSIM frame pickles and Bench2Drive HD maps are pickles; unpickling runs whatever globals a file
names, so a hostile file could execute code. ``RestrictedUnpickler`` resolves only an allow-list
of ``module.name`` globals (numpy's array and scalar reconstruction, a few builtins) and refuses
any other with a DatasetError naming the file. numpy 1.x spellings (``numpy.core``) are mapped
to numpy 2's ``numpy._core`` when numpy 2 is installed.
"""

from __future__ import annotations

import importlib
import pickle
from pathlib import Path
from typing import Any, Collection

import numpy as np

from te_label.foundation.errors import DatasetError

_NUMPY2 = int(np.__version__.split(".")[0]) >= 2


class RestrictedUnpickler(pickle.Unpickler):
    """``what`` names the kind of file in the refusal (``"NAVSIM pickle"``), ``why`` says what it may hold."""

    def __init__(self, fh: Any, path: Path, allowed: Collection[str], what: str, why: str) -> None:
        super().__init__(fh)
        self._path, self._allowed, self._what, self._why = path, allowed, what, why

    def find_class(self, module: str, name: str) -> Any:
        key = f"{module}.{name}"
        if key not in self._allowed:
            raise DatasetError(f"{self._what} {self._path}: refusing global {key!r} ({self._why})")
        if module.startswith("numpy.core") and _NUMPY2:
            module = "numpy._core" + module[len("numpy.core") :]
        return getattr(importlib.import_module(module), name)
