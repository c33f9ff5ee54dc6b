"""The NAVSIM frame index: what te-label needs of each log pickle to plan a run, read once.

A NAVSIM split is one pickle per log (trainval: ~14 GB of pickles). Planning a run needs only
each frame's key (token, timestamp, log, scene) and, for the lidar2ego check, the log's
``lidar2ego_*``; the frame dicts themselves (cameras, poses, ``anns``, ...) are needed only when
a frame is labelled. So:

- ``index_log`` unpickles a log once and keeps only those fields (``LogIndex``). It writes them
  to a small JSON file in the index cache (``$TE_LABEL_CACHE_DIR/navsim-index/``, default
  ``~/.cache/te-label/navsim-index/``), keyed by the pickle's resolved path and checked against
  its size and modification time; the next run (and every spawned worker) reads that instead of
  the pickle. JSON, not a pickle: the cache cannot execute code. An unwritable cache only costs
  time (the pickle is read again next time).
- ``LogFrames`` is the lazy per-log loader the adapter uses when a frame is labelled: it
  unpickles a log when one of its frames is first asked for, keeps the fields the adapter uses
  (``_KEPT`` plus the selected cameras) and holds the last ``max_logs`` logs (frames arrive in
  log order, so each log is read once per process).
- Frame tokens say nothing about the log that holds them (they are nuPlan lidar_pc tokens), so
  ``--tokens`` can skip the pickles that do not hold them only once their index is known: the
  first run over a split reads every pickle once, later runs read only the index files and, when
  labelling, the pickles of the selected frames.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

from te_label.foundation.errors import DatasetError

INDEX_FORMAT = 1
CACHE_SUBDIR = "navsim-index"


@dataclass(frozen=True)
class LogIndex:
    """The index of one log pickle."""

    pickle_path: Path
    # per frame, in pickle order: (token, timestamp_us, log_name, scene_name, scene_token)
    frames: tuple[tuple[str, int, str, str, str], ...]
    # the first frame's lidar2ego that is not the identity: (translation, rotation), else None
    lidar2ego: Optional[tuple[Any, Any]]
    from_cache: bool = False


def default_cache_dir() -> Path:
    base = os.environ.get("TE_LABEL_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache", "te-label"
    )
    return Path(base).expanduser() / CACHE_SUBDIR


def _cache_file(cache_dir: Path, resolved: Path) -> Path:
    return cache_dir / f"{hashlib.sha1(str(resolved).encode()).hexdigest()[:20]}.json"


def _stamp(path: Path) -> tuple[int, int]:
    st = path.stat()
    return st.st_size, st.st_mtime_ns


def _read_cached(cache_dir: Path, resolved: Path) -> Optional[LogIndex]:
    f = _cache_file(cache_dir, resolved)
    try:
        data = json.loads(f.read_text())
        size, mtime_ns = _stamp(resolved)
        if (
            data.get("format") != INDEX_FORMAT
            or data.get("pickle") != str(resolved)
            or data.get("size") != size
            or data.get("mtime_ns") != mtime_ns
        ):
            return None
        frames = tuple((str(t), int(ts), str(log), str(scene), str(st)) for t, ts, log, scene, st in data["frames"])
        l2e = data.get("lidar2ego")
        return LogIndex(resolved, frames, None if l2e is None else (l2e[0], l2e[1]), from_cache=True)
    except (OSError, ValueError, KeyError, TypeError):  # absent, partial or foreign: read the pickle
        return None


def _write_cached(cache_dir: Path, index: LogIndex, stamp: tuple[int, int]) -> None:
    def plain(v: Any) -> Any:
        try:
            import numpy as np

            return np.asarray(v, dtype=np.float64).reshape(-1).tolist()
        except (TypeError, ValueError):
            return repr(v)

    data = {
        "format": INDEX_FORMAT,
        "pickle": str(index.pickle_path),
        "size": stamp[0],
        "mtime_ns": stamp[1],
        "frames": [list(f) for f in index.frames],
        "lidar2ego": None if index.lidar2ego is None else [plain(index.lidar2ego[0]), plain(index.lidar2ego[1])],
    }
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=cache_dir, prefix=".", suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh)
        os.replace(tmp, _cache_file(cache_dir, index.pickle_path))
    except OSError:
        pass  # no cache: the next run reads the pickle again


def index_log(
    path: Path,
    dataroot: Path,
    load: Callable[[Path, Path], list[dict]],
    is_identity: Callable[[Any, Any], bool],
    cache_dir: Optional[Path],
) -> LogIndex:
    """The index of one pickle: from the cache when it is current, else by unpickling it (``load``)."""
    resolved = Path(path).resolve()
    if cache_dir is not None and resolved.is_relative_to(Path(dataroot).resolve()):
        cached = _read_cached(cache_dir, resolved)
        if cached is not None:
            return cached
    stamp = _stamp(resolved) if resolved.exists() else (0, 0)
    frames = load(path, dataroot)  # refuses pickles outside the dataroot, foreign globals, ...
    out = []
    lidar2ego = None
    for i, f in enumerate(frames):
        where = f"NAVSIM pickle {path} frame {i}"
        try:
            token = str(f["token"])
            timestamp_us = int(f["timestamp"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"{where}: needs a token and an integer timestamp (microseconds): {exc!r}") from None
        log_name = str(f.get("log_name") or Path(path).stem)
        scene_token = str(f.get("scene_token") or log_name)
        scene = str(f.get("scene_name") or scene_token)
        out.append((token, timestamp_us, log_name, scene, scene_token))
        t, q = f.get("lidar2ego_translation"), f.get("lidar2ego_rotation")
        if lidar2ego is None and not (t is None and q is None) and not is_identity(t, q):
            lidar2ego = (t, q)
    index = LogIndex(resolved, tuple(out), lidar2ego)
    del frames
    if cache_dir is not None:
        _write_cached(cache_dir, index, stamp)
    return index


class LogFrames:
    """Frame dicts of the logs, read when first needed, the last ``max_logs`` logs held."""

    def __init__(
        self,
        dataroot: Path,
        load: Callable[[Path, Path], list[dict]],
        keep: Callable[[Mapping[str, Any]], dict],
        max_logs: int = 2,
    ) -> None:
        self.dataroot, self._load, self._keep, self.max_logs = dataroot, load, keep, max(1, max_logs)
        self._held: OrderedDict[Path, list[dict]] = OrderedDict()
        self.reads = 0  # pickles unpickled by this loader

    def frames_of(self, path: Path) -> list[dict]:
        held = self._held.get(path)
        if held is None:
            raw = self._load(path, self.dataroot)
            self.reads += 1
            held = [self._keep(f) for f in raw]
            del raw
            self._held[path] = held
            while len(self._held) > self.max_logs:
                self._held.popitem(last=False)
        else:
            self._held.move_to_end(path)
        return held

    def __getstate__(self) -> dict:  # a worker gets the loader, not what it holds
        state = dict(self.__dict__)
        state["_held"] = OrderedDict()
        return state
