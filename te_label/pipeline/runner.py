"""Chain the stages over a dataset: plan shards, skip what is written, label, write atomically.

The unit of work is a shard: a fixed-size chunk of the dataset's frames in their stable order
(scene, then time). Its file name carries its index and a digest of the configuration hash and
its frame tokens, so a rerun with the same configuration finds it and skips it, and a rerun
with another configuration never mistakes it for its own. Memory is bounded by one shard.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

from tqdm import tqdm

from te_label import __version__
from te_label.datasets import DatasetAdapter, open_adapter
from te_label.datasets.images import check_image
from te_label.depth import DepthBackend, open_depth_backend
from te_label.detect import BoxSource, open_box_source
from te_label.errors import ConfigError, FrameError, OutputError, StrictModeError
from te_label.lift import FusionParams, lift_frame
from te_label.pipeline.components import COMPONENTS, open_component
from te_label.pipeline.config import RunConfig
from te_label.pipeline.summary import ShardSummary, summarize_shards
from te_label.pipeline.timers import StageTimers
from te_label.records import (
    STATUS_ERROR,
    STATUS_NO_ANNOTATION,
    STATUS_OK,
    CameraRef,
    Frame,
    FrameKey,
    FrameRecord,
)
from te_label.records.arrow import schema_of
from te_label.shards.reader import SHARD_DIR, read_shard_metadata
from te_label.shards.writer import TMP_SUFFIX, write_records, write_shard


@dataclass(frozen=True)
class ShardPlan:
    index: int
    shard_id: str
    keys: tuple[FrameKey, ...]

    @property
    def file_name(self) -> str:
        return f"{self.shard_id}.parquet"


def plan_shards(keys: Sequence[FrameKey], frames_per_shard: int, config_hash: str, dataset: str) -> list[ShardPlan]:
    plans = []
    for index, start in enumerate(range(0, len(keys), frames_per_shard)):
        chunk = tuple(keys[start : start + frames_per_shard])
        digest = hashlib.sha1((config_hash + "\n" + "\n".join(k.frame_token for k in chunk)).encode()).hexdigest()[:10]
        plans.append(ShardPlan(index, f"{dataset}-{index:05d}-{digest}", chunk))
    return plans


@dataclass
class RunSummary:
    out: Path
    config_hash: str
    frames_planned: int
    frames_labelled: int  # this run
    shards_written: int
    shards_skipped: int
    elapsed_s: float
    timers: dict
    totals: ShardSummary = field(repr=False)

    @property
    def num_errors(self) -> int:
        return self.totals.status.get(STATUS_ERROR, 0)

    def as_dict(self) -> dict:
        return {
            "out": str(self.out),
            "config_hash": self.config_hash,
            "te_label_version": __version__,
            "frames_planned": self.frames_planned,
            "frames_labelled_this_run": self.frames_labelled,
            "shards_written": self.shards_written,
            "shards_skipped": self.shards_skipped,
            "elapsed_s": round(self.elapsed_s, 3),
            "frames_per_s": round(self.frames_labelled / self.elapsed_s, 3) if self.elapsed_s > 0 else None,
            "timers": self.timers,
            "totals": self.totals.as_dict(),
        }


class FrameLabeller:
    """Labels one frame at a time: load, boxes, image check, LiDAR, depth and lift."""

    def __init__(self, adapter: DatasetAdapter, boxes: BoxSource, depth: DepthBackend, fusion: FusionParams, timers: StageTimers) -> None:
        self.adapter, self.boxes, self.depth, self.fusion, self.timers = adapter, boxes, depth, fusion, timers

    def __call__(self, key: FrameKey) -> FrameRecord:
        return self.label(key)[0]

    def label(self, key: FrameKey) -> tuple[FrameRecord, Optional[Frame]]:
        """The frame's record, and the loaded frame (None when it could not be loaded)."""
        frame: Optional[Frame] = None
        try:
            with self.timers("load"):
                frame = self.adapter.load_frame(key)
            with self.timers("boxes"):
                detections = self.boxes.boxes_for(frame)
            if detections is None:
                return make_record(key, frame, STATUS_NO_ANNOTATION, None, ()), frame
            with self.timers("image"):
                for view in frame.cameras:
                    check_image(view, key.frame_token)
            points = None
            if frame.lidar is not None:
                with self.timers("lidar"):
                    points = frame.lidar.load()
            with self.timers("lift"):
                tes = lift_frame(frame, detections, self.depth, self.fusion, points)
            return make_record(key, frame, STATUS_OK, None, tuple(tes)), frame
        except FrameError as exc:
            return make_record(key, frame, STATUS_ERROR, str(exc), ()), frame


def make_record(key: FrameKey, frame: Optional[Frame], status: str, error: Optional[str], tes: tuple) -> FrameRecord:
    cameras: tuple[CameraRef, ...] = ()
    lidar_path = lidar_ts = pose = None
    if frame is not None:
        cameras = tuple(CameraRef(v.name, v.image_relpath, v.timestamp_us) for v in frame.cameras)
        if frame.lidar is not None:
            lidar_path, lidar_ts = frame.lidar.relpath, frame.lidar.timestamp_us
        if frame.cameras:
            pose = tuple(float(x) for x in frame.cameras[0].world_SE3_ego.matrix.reshape(-1))
    return FrameRecord(
        dataset=key.dataset, log=key.log, scene=key.scene, scene_token=key.scene_token,
        frame_token=key.frame_token, timestamp_us=key.timestamp_us, status=status, error=error,
        cameras=cameras, lidar_path=lidar_path, lidar_timestamp_us=lidar_ts, world_SE3_ego=pose,
        num_tes=len(tes), tes=tes,
    )


def open_sources(cfg: RunConfig) -> tuple[DatasetAdapter, BoxSource, DepthBackend]:
    adapter = open_adapter(cfg.dataset, cfg.dataroot, version=cfg.version, cameras=cfg.cameras, scenes=cfg.scenes)
    if cfg.box_source == "detector":
        boxes = open_box_source("detector", cfg.detect.model, cameras=cfg.cameras, **{k: v for k, v in vars(cfg.detect).items() if k != "model"})
    elif cfg.box_source == "openlanev2":
        boxes = open_box_source("openlanev2", cfg.openlanev2)
        missing = [c for c in boxes.cameras if c not in cfg.cameras]
        if missing:
            raise ConfigError(f"OpenLane-V2 boxes are in {missing}, which is not among the selected cameras {list(cfg.cameras)}")
    else:
        boxes = open_box_source("boxes", cfg.boxes, cameras=cfg.cameras)
    depth = open_depth_backend(cfg.depth.backend, **{k: v for k, v in vars(cfg.depth).items() if k != "backend"})
    return adapter, boxes, depth


def _prepare_out(shard_dir: Path, config_hash: str, force: bool, planned: set[str], component_dirs: Sequence[Path] = ()) -> None:
    shard_dir.mkdir(parents=True, exist_ok=True)
    for folder in (shard_dir, *component_dirs):
        for tmp in folder.glob(f".*{TMP_SUFFIX}"):
            tmp.unlink()  # left by a killed run; never a complete shard
    existing = [p for p in shard_dir.glob("*.parquet")]
    if force:
        for folder in (shard_dir, *component_dirs):
            for p in folder.glob("*.parquet"):
                p.unlink()
        return
    foreign = []
    for p in existing:
        try:
            h = read_shard_metadata(p).get("config_hash")
        except Exception:  # unreadable: not ours to trust
            h = None
        if h != config_hash:
            foreign.append(p.name)
        elif p.name not in planned:
            p.unlink()  # same configuration, superseded selection (e.g. another --limit)
    if foreign:
        raise OutputError(
            f"{shard_dir} holds {len(foreign)} shard(s) of another configuration (e.g. {foreign[0]}); "
            "use another --out or --force to replace them"
        )


def run(cfg: RunConfig, log: Callable[[str], None] = lambda m: print(m, file=sys.stderr)) -> RunSummary:
    t0 = time.perf_counter()
    timers = StageTimers()
    config_hash = cfg.config_hash()
    with timers("index"):
        adapter, boxes, depth = open_sources(cfg)
        keys = adapter.frame_keys()
    if cfg.limit is not None:
        keys = keys[: cfg.limit]
    plans = plan_shards(keys, cfg.frames_per_shard, config_hash, cfg.dataset)
    out = Path(cfg.out)
    shard_dir = out / SHARD_DIR
    components = [open_component(stage) for stage in cfg.stages if stage in COMPONENTS]
    _prepare_out(shard_dir, config_hash, cfg.force, {p.file_name for p in plans}, [out / c.name for c in components])
    (out / "config.json").write_text(json.dumps({"config_hash": config_hash, "config": cfg.to_dict()}, indent=2) + "\n")

    todo = [p for p in plans if not (shard_dir / p.file_name).exists()]
    skipped = len(plans) - len(todo)
    if skipped:
        log(f"resuming: {skipped} of {len(plans)} shard(s) already written, {sum(len(p.keys) for p in todo)} frame(s) to go")
    labeller = FrameLabeller(adapter, boxes, depth, FusionParams(**vars(cfg.fusion)), timers)
    fusion_meta = {"config": cfg.hashed_dict()}
    labelled = 0
    bar = tqdm(total=len(keys), initial=len(keys) - sum(len(p.keys) for p in todo), unit="frame",
               disable=not cfg.progress, dynamic_ncols=True, file=sys.stderr)
    try:
        for plan in todo:
            records = []
            extra_rows: dict[str, list] = {c.name: [] for c in components}
            for key in plan.keys:
                record, frame = labeller.label(key)
                for comp in components:
                    with timers(comp.name):
                        row = comp.compute(frame, record)
                    if row is not None:
                        extra_rows[comp.name].append(row)
                if record.status == STATUS_ERROR:
                    if cfg.strict:
                        raise StrictModeError(f"--strict: {record.error}")
                    log(f"error: {record.error}")
                records.append(record)
                labelled += 1
                bar.update(1)
            with timers("write"):
                for comp in components:  # components first: the frames shard marks the unit complete
                    write_records(out / comp.name / plan.file_name, extra_rows[comp.name], schema_of(comp.record_type),
                                  config_hash, plan.shard_id, fusion_meta, comp.schema_version)
                write_shard(shard_dir / plan.file_name, records, config_hash, plan.shard_id, fusion_meta)
    finally:
        bar.close()
    totals = summarize_shards([shard_dir / p.file_name for p in plans])
    summary = RunSummary(out, config_hash, len(keys), labelled, len(todo), skipped, time.perf_counter() - t0, timers.as_dict(), totals)
    tmp = out / f".run.json.{os.getpid()}{TMP_SUFFIX}"
    tmp.write_text(json.dumps(summary.as_dict(), indent=2) + "\n")
    os.replace(tmp, out / "run.json")
    return summary
