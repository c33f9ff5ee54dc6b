"""Checks of the values adapters read from tables and of the sensor files they open (one frame's error each).

Every check raises ``FrameError`` naming the frame, the file and the field, so that a malformed
value becomes that frame's error row instead of failing its whole unit.
"""

from __future__ import annotations

import functools
import math
import os
import stat
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from te_label.foundation.errors import DatasetError, FrameError

QUATERNION_NORM_TOLERANCE = 1e-3  # |‖q‖ - 1| above this is a corrupted rotation, not float rounding
MAX_IMAGE_BYTES = 256 << 20  # a 12-bit 8K PNG is ~200 MB; anything larger is not a camera frame
MAX_LIDAR_BYTES = 512 << 20  # a nuScenes sweep is ~1 MB, a merged NAVSIM .pcd tens of MB


def field(row: Mapping[str, Any], name: str, frame_token: str, table: Path, what: str) -> Any:
    """``row[name]``, or a FrameError naming the table row (``what``) and the field."""
    if not isinstance(row, Mapping) or name not in row:
        raise FrameError(frame_token, f"{what} has no field {name!r}", table, "load")
    return row[name]


def integer(row: Mapping[str, Any], name: str, frame_token: str, table: Path, what: str) -> int:
    value = field(row, name, frame_token, table, what)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value != int(value):
        raise FrameError(frame_token, f"{what}: {name} must be an integer, got {value!r}", table, "load")
    return int(value)


def numbers(row: Mapping[str, Any], name: str, shape: tuple[int, ...], frame_token: str, table: Path, what: str) -> np.ndarray:
    """A finite float array of ``shape`` (e.g. a 3x3 intrinsic matrix); bools and text are refused."""
    value = field(row, name, frame_token, table, what)
    if type(value) is list and len(shape) == 1 and len(value) == shape[0]:
        # the usual case, a flat list of plain numbers (a pose's rotation or translation): checked in Python, ~4x
        # faster than the general path below for 3-4 values (two poses a frame)
        if all((type(v) is float or type(v) is int) and math.isfinite(v) for v in value):
            return np.array(value, dtype=np.float64)
    try:
        if isinstance(value, (str, bytes, bool)):
            raise ValueError
        arr = np.asarray(value)
        if arr.dtype.kind not in "iuf":  # an object array holds text, bools or None
            raise ValueError
        arr = arr.astype(np.float64)
    except (TypeError, ValueError):
        raise FrameError(frame_token, f"{what}: {name} must be numbers {list(shape)}, got {value!r}", table, "load") from None
    if arr.shape != shape:
        raise FrameError(frame_token, f"{what}: {name} must be numbers {list(shape)}, got {value!r}", table, "load")
    if not np.all(np.isfinite(arr)):
        raise FrameError(frame_token, f"{what}: {name} is not finite: {value!r}", table, "load")
    return arr


def unit_quaternion(row: Mapping[str, Any], name: str, frame_token: str, table: Path, what: str) -> np.ndarray:
    """A (w, x, y, z) rotation whose norm is 1 within ``QUATERNION_NORM_TOLERANCE`` (never silently renormalised)."""
    q = numbers(row, name, (4,), frame_token, table, what)
    norm = float(np.linalg.norm(q))
    if norm < 1e-8:
        raise FrameError(frame_token, f"{what}: {name} has zero norm: {value_of(q)}", table, "load")
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise FrameError(
            frame_token, f"{what}: {name} has norm {norm:.6g}, not a unit quaternion (tolerance 1e-3)", table, "load"
        )
    return q


def value_of(arr: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.6g}" for x in arr.reshape(-1)) + "]"


def confined(root: Path, relpath: Any, frame_token: str, table: Path, what: str) -> Path:
    """``root / relpath`` when it stays inside ``root`` (no absolute path, no ``..``, no symlink out)."""
    if not isinstance(relpath, str) or not relpath:
        raise FrameError(frame_token, f"{what}: filename must be a relative path, got {relpath!r}", table, "load")
    path = root / relpath
    # string tests, not pathlib's (which parses each path again): the real path is the root's or below it
    real, real_root = _realpath(path), _realpath_dir(os.fspath(root))
    if os.path.isabs(relpath) or not (real == real_root or real.startswith(real_root.rstrip(os.sep) + os.sep)):
        raise FrameError(frame_token, f"{what}: filename {relpath!r} resolves outside the dataroot {root}", table, "load")
    return path


def _realpath(path: Path) -> str:
    """``os.path.realpath(path)`` with the folder part resolved once per folder.

    Two frames' files share their folders (``samples/CAM_FRONT``): resolving every component of
    every path again (an lstat each) cost ~0.1-0.4 ms a file, a tenth of the whole per-frame work
    of a size-prior lift. The file itself is checked each time (one lstat): a symlink is resolved
    in full.
    """
    folder, name = os.path.split(os.fspath(path))
    if name in ("", ".", "..") or os.path.islink(path):
        return os.path.realpath(path)
    return os.path.join(_realpath_dir(folder), name)


@functools.lru_cache(maxsize=1024)
def _realpath_dir(folder: str) -> str:
    return os.path.realpath(folder)


def regular_file(path: Path, frame_token: str, stage: str, kind: str, max_bytes: int) -> int:
    """The file's size; FrameError when it is missing, not a regular file (a FIFO would block), or implausibly large."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FrameError(frame_token, f"{kind} is missing", path, stage) from None
    except OSError as exc:
        raise FrameError(frame_token, f"{kind} cannot be read: {exc}", path, stage) from None
    if not stat.S_ISREG(st.st_mode):
        raise FrameError(frame_token, f"{kind} is not a regular file (a FIFO, device or folder)", path, stage)
    if st.st_size > max_bytes:
        raise FrameError(
            frame_token,
            f"{kind} is {st.st_size / 2**20:.0f} MiB, above the {max_bytes >> 20} MiB limit for one file",
            path,
            stage,
        )
    return st.st_size


def duplicate_token(
    where: Path | str, key: str, token: Any, also: Path | str | None = None, fix: str = "fix the table"
) -> DatasetError:
    """The error of a token that a dataset's format makes unique but that appears twice (every adapter's wording).

    ``where``: the table or file holding the second occurrence; ``also``: the file of the first, when it is another.
    """
    other = f" (also in {also})" if also is not None and str(also) != str(where) else ""
    return DatasetError(f"{where}: {key} {token} appears more than once{other} (a dataset error: {fix})")


def unique_tokens(rows: list, table: Path, key: str = "token") -> None:
    """A table's tokens must be unique (a duplicated row would label a frame twice or let the last row win)."""
    seen: set = set()
    for row in rows:
        token = row.get(key) if isinstance(row, dict) else None
        if token is None:
            raise DatasetError(f"{table}: a row has no {key!r} ({str(row)[:120]})")
        if token in seen:
            raise duplicate_token(table, key, token)
        seen.add(token)
