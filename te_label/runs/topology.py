"""``te-label topo``: the ``topo`` stage over a run folder that is already labelled.

For every frames shard ``RUN/shards/<shard_id>.parquet`` it writes ``RUN/topology/<shard_id>.parquet``
(atomically; the shard's ``config_hash`` and ``shard_id`` in its metadata, plus the topology
options under ``te_label.stages.topo``), skipping shards whose topology file exists unless ``force``.
Frames are reloaded through the run's dataset adapter (``RUN/config.json``: dataset, dataroot,
cameras) so that the component sees them exactly as in ``te-label run``; when the dataroot is
gone, the frame records alone are used (nuScenes frames are then joined to OpenLane-V2 by their
recorded CAM_FRONT timestamp and scene token). The OpenLane-V2 folder defaults to the run's
``openlanev2``, and, for an OpenLane-V2 dataset run, its dataroot. Sentences are embedded per
shard in batches, each distinct sentence once.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

import pyarrow.parquet as pq

from te_label.foundation.errors import ConfigError, FrameError, TELabelError
from te_label.foundation.records import FrameKey, FrameRecord
from te_label.foundation.records.arrow import from_row, schema_of, to_row
from te_label.io.shards.reader import read_shard_metadata
from te_label.io.shards.writer import TMP_SUFFIX, write_rows
from te_label.pipeline.run_folder import RunFolder
from te_label.runs.topology_summary import TOPOLOGY_DIR, summarize_topology
from te_label.stages.topo.component import TopologyComponent
from te_label.stages.topo.records import TOPO_OK


def _open_adapter(folder: RunFolder, log: Callable[[str], None]):
    if not folder.config_values().get("dataroot"):
        return None
    try:
        return folder.open_dataset()
    except TELabelError as exc:
        log(f"note: frames are not reloaded ({exc}); using the frame records only")
        return None


def run_topology(
    run_dir: str | Path,
    openlanev2: Optional[str] = None,
    options: Optional[Mapping[str, Any]] = None,
    force: bool = False,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
) -> dict:
    """Write the topology table of a labelled run folder; returns counts and the table's summary."""
    folder = RunFolder(run_dir)
    run_dir, files = folder.path, folder.require_shards()
    cfg = folder.config_values()
    values = dict(options or {})
    olv2 = openlanev2 or cfg.get("openlanev2")
    if not olv2 and cfg.get("dataset") == "openlanev2":
        olv2 = cfg.get("dataroot")
    if olv2 and not Path(olv2).is_dir():
        raise ConfigError(f"OpenLane-V2 folder does not exist: {olv2}")
    comp = TopologyComponent(options=values, openlanev2=olv2)
    adapter = _open_adapter(folder, log)
    out_dir = folder.table_dir(TOPOLOGY_DIR)
    out_dir.mkdir(parents=True, exist_ok=True)
    for tmp in out_dir.glob(f".*{TMP_SUFFIX}"):
        tmp.unlink()
    written = skipped = 0
    meta_extra = {"topo": comp.options.hashed()}
    for f in files:
        target = out_dir / f.name
        if target.exists() and not force:
            skipped += 1
            continue
        meta = read_shard_metadata(f)
        records = [from_row(FrameRecord, r) for r in pq.read_table(f).to_pylist()]
        rows = []
        for rec in records:
            frame = None
            if adapter is not None:
                key = FrameKey(rec.dataset, rec.log, rec.scene, rec.scene_token, rec.frame_token, rec.timestamp_us)
                try:
                    frame = adapter.load_frame(key)
                except FrameError:
                    frame = None
            rows.append(comp.compute(frame, rec, encode=False))
        enc = comp.encoder
        if enc is not None:
            ok = [i for i, r in enumerate(rows) if r.status == TOPO_OK and r.sentence]
            vecs = enc.encode([rows[i].sentence for i in ok])
            for i, v in zip(ok, vecs):
                rows[i] = dataclasses.replace(
                    rows[i], encoder=enc.name, embedding_dim=enc.dim, embedding=tuple(float(x) for x in v)
                )
        write_rows(
            target,
            [to_row(r) for r in rows],
            schema_of(comp.record_type),
            meta.get("config_hash", ""),
            meta.get("shard_id", f.stem),
            meta_extra,
            comp.schema_version,
        )
        written += 1
    summary = summarize_topology(sorted(out_dir.glob("*.parquet")))
    return {
        "written": written,
        "skipped": skipped,
        "folder": str(out_dir),
        "summary": summary,
        "encoded": None if comp.encoder is None else comp.encoder.encoded,
    }


__all__ = ["run_topology"]
