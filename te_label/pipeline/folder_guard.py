"""What keeps a run folder's labels safe: the lock, the identity of the run's inputs, the check of what resume skips.

- **Lock.** A run holds ``RUN/.te-label.lock`` (``fcntl.flock``) for its whole lifetime. A second run on the
  folder is *refused* at once, naming the holder (waiting could hang a job array for hours, and the
  second run is nearly always a mistake). ``--shard i/N`` slices of one configuration share the lock
  (``LOCK_SH``); a slice of another configuration is refused while slices hold it.
- **Inputs.** The config hash covers the options; the inputs they point at are identified beside it
  in ``config.json`` (``inputs``): the dataroot by the frames it lists (a digest of their tokens and
  timestamps: a moved or copied dataset is the same dataset), a digest of the boxes file (content), of the
  OpenLane-V2 index (names, sizes and modification times of its ``info/*.json`` files: hashing their
  content would read gigabytes on every rerun) and of the local model weights (content). The config
  hash is unchanged by this, so folders written before keep their hash. A rerun whose inputs differ
  from the folder's is refused, naming the input (``--force`` relabels everything).
- **Resume check.** Every table a rerun would skip is read in full (footer and every page) and its
  row count compared with its manifest (the frames shard: its planned frames, in order; the
  component tables: the counts the frames shard recorded when it was written). A table that fails
  is named and its unit is relabelled; nothing else is.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import socket
import time
from pathlib import Path
from typing import IO, Any, Optional, Sequence

import pyarrow.parquet as pq

from te_label.foundation.errors import OutputError
from te_label.io.shards.reader import read_shard_metadata

LOCK_FILE = ".te-label.lock"
PREPARE_LOCK_FILE = ".te-label.prepare.lock"
COMPONENT_ROWS_KEY = "component_rows"  # frames shard metadata: {component name: rows written}
_CHUNK = 1 << 20
PREPARE_WAIT_S = 120.0  # longest wait for another run to finish checking the folder


# -- the lock -----------------------------------------------------------------------------------
class RunLock:
    """The run folder's lifetime lock (exclusive, or shared by ``--shard`` slices of one configuration)."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self._fh: Optional[IO[str]] = None
        self._prep: Optional[IO[str]] = None

    def _holder(self) -> str:
        try:
            text = (self.folder / LOCK_FILE).read_text().strip()
        except OSError:
            text = ""
        return f" ({text})" if text else ""

    def acquire(self, shared: bool, config_hash: str, folder_config_hash: Any) -> None:
        """Take the lock or raise OutputError. ``folder_config_hash``: a callable giving config.json's hash now."""
        self.folder.mkdir(parents=True, exist_ok=True)
        # the check-and-write of config.json happens under a short exclusive lock, so two slices of
        # different configurations starting together cannot both pass it
        self._prep = open(self.folder / PREPARE_LOCK_FILE, "a+")
        deadline = time.monotonic() + PREPARE_WAIT_S
        while True:  # held for the seconds another run takes to check the folder
            try:
                fcntl.flock(self._prep, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    self._prep.close()
                    self._prep = None
                    raise OutputError(
                        f"{self.folder} is being checked by another te-label run{self._holder()} for over "
                        f"{PREPARE_WAIT_S:.0f} s; wait for it to finish or use another --out"
                    ) from None
                time.sleep(0.05)
        fh = open(self.folder / LOCK_FILE, "a+")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            alone = True
        except BlockingIOError:
            alone = False
        if not alone:
            if not shared:
                holder = self._holder()
                fh.close()
                self.release()
                raise OutputError(
                    f"{self.folder} is in use by another te-label run{holder}; wait for it to finish or use another --out"
                )
            try:
                fcntl.flock(fh, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = self._holder()
                fh.close()
                self.release()
                raise OutputError(
                    f"{self.folder} is in use by another te-label run{holder}; wait for it to finish or use another --out"
                ) from None
            other = folder_config_hash()
            if other is not None and other != config_hash:
                fh.close()
                self.release()
                raise OutputError(
                    f"{self.folder} is being labelled by --shard slices of another configuration ({other}); "
                    "slices sharing a folder must share their configuration"
                )
        elif shared:
            fcntl.flock(fh, fcntl.LOCK_SH)  # downgrade: the other slices may join
        if alone:
            fh.seek(0)
            fh.truncate()
            fh.write(f"pid {os.getpid()} on {socket.gethostname()}, since {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
            fh.flush()
        self._fh = fh

    def prepared(self) -> None:
        """config.json is written: other slices may start their check."""
        if self._prep is not None:
            fcntl.flock(self._prep, fcntl.LOCK_UN)
            self._prep.close()
            self._prep = None

    def release(self) -> None:
        self.prepared()
        if self._fh is not None:
            fcntl.flock(self._fh, fcntl.LOCK_UN)
            self._fh.close()
            self._fh = None


# -- the inputs' identity -----------------------------------------------------------------------
def _file_digest(path: Path, h: "hashlib._Hash") -> None:
    with path.open("rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)


def content_digest(path: Path) -> str:
    """sha256 of a file's content, or of a folder's files (relative names and contents, in name order)."""
    h = hashlib.sha256()
    if path.is_dir():
        for f in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(f.relative_to(path).as_posix().encode() + b"\0")
            _file_digest(f, h)
    else:
        _file_digest(path, h)
    return "sha256:" + h.hexdigest()[:32]


def listing_digest(root: Path, pattern: str) -> str:
    """A digest of the names, sizes and modification times of ``root``'s files matching ``pattern``."""
    h = hashlib.sha256()
    for f in sorted(root.glob(pattern)):
        st = f.stat()
        h.update(f"{f.relative_to(root).as_posix()}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return "listing:" + h.hexdigest()[:32]


def _local_model(spec: Optional[str]) -> Optional[Path]:
    if not spec:
        return None
    p = Path(spec).expanduser()
    return p if p.exists() else None  # a built-in name or a hub id: the name (hashed in the config) is its identity


def frames_digest(keys: Sequence[Any]) -> str:
    """A digest of the frames a dataroot lists (dataset, log, scene, tokens, timestamps), in order."""
    h = hashlib.sha256()
    for k in keys:
        h.update(f"{k.dataset}\0{k.log}\0{k.scene}\0{k.scene_token}\0{k.frame_token}\0{k.timestamp_us}\n".encode())
    return "frames:" + h.hexdigest()[:32]


def input_identity(cfg: Any, keys: Sequence[Any]) -> dict[str, str]:
    """What the run's options point at, identified (see the module docstring); ``keys``: the selected frames."""
    ident: dict[str, str] = {"dataroot": frames_digest(keys)}
    if cfg.box_source == "boxes" and cfg.boxes:
        boxes = Path(cfg.boxes).expanduser()
        ident["boxes"] = content_digest(boxes) if boxes.is_file() else "absent"
    if cfg.box_source == "openlanev2" and cfg.openlanev2:
        root = Path(cfg.openlanev2).expanduser()
        ident["openlanev2"] = listing_digest(root, "**/info/*.json") if root.is_dir() else "absent"
    for name, spec in (("detect.model", cfg.detect.model if cfg.box_source == "detector" else None),
                       ("depth.model", cfg.depth.model),
                       ("topo.encoder", cfg.topo.encoder if "topo" in cfg.stages else None)):  # fmt: skip
        local = _local_model(spec)
        if local is not None:
            ident[name] = content_digest(local)
    return ident


def changed_inputs(before: Any, now: dict[str, str]) -> list[str]:
    """The inputs whose identity differs (``[]`` when the folder recorded none: written before inputs were)."""
    if not isinstance(before, dict):
        return []
    return sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))


# -- verifying a table resume would skip ---------------------------------------------------------
def table_problem(path: Path, expected_rows: Optional[int], expected_tokens: Optional[Sequence[str]] = None) -> Optional[str]:
    """Why ``path`` cannot be trusted (None when it reads back whole with the expected rows)."""
    if not path.is_file():
        return "missing"
    try:
        pf = pq.ParquetFile(path, page_checksum_verification=True)  # pages written without CRCs pass
        n = pf.metadata.num_rows
        read = 0
        tokens: list[str] = []
        for i in range(pf.num_row_groups):  # every page, decompressed and decoded
            rg = pf.read_row_group(i)
            read += rg.num_rows
            if expected_tokens is not None and "frame_token" in rg.column_names:
                tokens.extend(rg.column("frame_token").to_pylist())
    except Exception as exc:  # pyarrow raises OSError / ArrowInvalid / ArrowException on garbled files
        return f"unreadable ({type(exc).__name__}: {exc})"
    if read != n:
        return f"footer says {n} rows, pages hold {read}"
    if expected_rows is not None and n != expected_rows:
        return f"{n} rows, its manifest says {expected_rows}"
    if expected_tokens is not None and tokens != list(expected_tokens):
        return "its frames are not the planned frames"
    return None


def component_manifest(frames_shard: Path) -> Optional[dict[str, int]]:
    """The component row counts a frames shard recorded (None for shards written before they were)."""
    try:
        raw = read_shard_metadata(frames_shard).get(COMPONENT_ROWS_KEY)
        return {str(k): int(v) for k, v in json.loads(raw).items()} if raw else None
    except Exception:
        return None
