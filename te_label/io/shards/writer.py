"""Atomic shard writes: a temporary file in the same folder, fsync, then rename."""

from __future__ import annotations

import json
import os
import re
import socket
import sys
import threading
from pathlib import Path
from typing import Mapping, Sequence

import pyarrow as pa
import pyarrow.parquet as pq

from te_label import __version__
from te_label.foundation.records.arrow import to_row
from te_label.io.shards.schema import SCHEMA_VERSION

META_PREFIX = "te_label."
TMP_SUFFIX = ".tmp"


def shard_metadata(
    config_hash: str, shard_id: str, extra: Mapping[str, object] | None = None, schema_version: str = SCHEMA_VERSION
) -> dict[bytes, bytes]:
    meta = {
        "schema_version": schema_version,
        "version": __version__,
        "config_hash": config_hash,
        "shard_id": shard_id,
    }
    for k, v in (extra or {}).items():
        meta[k] = v if isinstance(v, str) else json.dumps(v, sort_keys=True)
    return {f"{META_PREFIX}{k}".encode(): str(v).encode() for k, v in meta.items()}


def write_table_atomic(path: Path, table: pa.Table) -> Path:
    """Write ``table`` to ``path`` through a temporary file and a rename; never a partial file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{socket.gethostname()}-{os.getpid()}{TMP_SUFFIX}")
    try:
        with tmp.open("wb") as fh:
            # page CRCs: a flipped byte that still decompresses is caught when resume verifies the file
            pq.write_table(table, fh, compression="zstd", write_page_checksum=True)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    try:  # make the rename durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError:
        pass
    return path


def write_records(
    path: Path,
    records: Sequence[object],
    schema: pa.Schema,
    config_hash: str,
    shard_id: str,
    extra_metadata: Mapping[str, object] | None = None,
    schema_version: str = SCHEMA_VERSION,
) -> Path:
    return write_rows(path, [to_row(r) for r in records], schema, config_hash, shard_id, extra_metadata, schema_version)


class _NoPandas:
    """A meta-path finder that refuses ``pandas`` (used for one probe, see ``_arrow_without_pandas``)."""

    def find_spec(self, name: str, path: object = None, target: object = None) -> None:
        if name == "pandas" or name.startswith("pandas."):
            raise ImportError("te-label: pandas is not needed to convert rows")
        return None


_PANDAS_PROBED = threading.Lock()
_pandas_probe_done = False


def _arrow_without_pandas() -> None:
    """Let pyarrow convert Python rows without importing pandas (0.3-0.9 s once per process).

    pyarrow's first conversion of Python values (``pa.array``, ``Table.from_pylist``) imports
    pandas only to ask whether the values are pandas objects (``_is_array_like`` in pyarrow's
    array.pxi); te-label never hands it any. One probe conversion with pandas refused makes
    pyarrow note "no pandas" and go on; pandas stays importable, and pyarrow imports it when a
    pandas method is called (``to_pandas``, ``from_pandas``). Nothing is done when pandas is
    already loaded.
    """
    global _pandas_probe_done
    with _PANDAS_PROBED:
        if _pandas_probe_done:
            return
        _pandas_probe_done = True
        if "pandas" in sys.modules:
            return
        blocker = _NoPandas()
        sys.meta_path.insert(0, blocker)
        try:
            pa.array([0])
        except ImportError:
            pass
        finally:
            sys.meta_path.remove(blocker)


def write_rows(
    path: Path,
    rows: Sequence[dict],
    schema: pa.Schema,
    config_hash: str,
    shard_id: str,
    extra_metadata: Mapping[str, object] | None = None,
    schema_version: str = SCHEMA_VERSION,
) -> Path:
    """Rows already converted with ``to_row`` (e.g. in a worker process), written atomically."""
    _arrow_without_pandas()
    table = pa.Table.from_pylist(list(rows), schema=schema).replace_schema_metadata(
        shard_metadata(config_hash, shard_id, extra_metadata, schema_version)
    )
    return write_table_atomic(path, table)


_TMP_NAME = re.compile(r"^\.(?P<name>.+\.(?:parquet|json))\.(?P<host>.+)-(?P<pid>\d+)" + re.escape(TMP_SUFFIX) + "$")


def tmp_is_stale(path: Path) -> bool:
    """A temporary file (``.<name>.<host>-<pid>.tmp``) left by a dead process on this host.

    Files of other hosts, or of live processes, may belong to live writers and are kept.
    """
    m = _TMP_NAME.match(Path(path).name)
    if m is None:
        return True
    if m["host"] != socket.gethostname():
        return False
    pid = int(m["pid"])
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False
