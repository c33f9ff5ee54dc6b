"""Label frames: one frame in, its record (and component rows, and stage timings) out.

A ``Worker`` holds everything one process needs (opened sources, components); executors
create one per process and feed it frame keys.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Optional

from te_label.foundation.errors import FrameError
from te_label.foundation.records import (
    STATUS_ERROR,
    STATUS_NO_ANNOTATION,
    STATUS_OK,
    CameraRef,
    Detection2D,
    Frame,
    FrameKey,
    FrameRecord,
    te_class,
)
from te_label.foundation.records.arrow import to_row
from te_label.foundation.records.te3d import UnliftedTE
from te_label.io.datasets import DatasetAdapter
from te_label.io.datasets.images import FrameImages, check_image
from te_label.pipeline.components import COMPONENTS, FrameComponent, open_component
from te_label.pipeline.config import RunConfig
from te_label.pipeline.sources import Sources, open_sources
from te_label.pipeline.timers import StageTimers
from te_label.stages.depth import DepthBackend
from te_label.stages.detect import BoxSource
from te_label.stages.lift import FusionParams, lift_frame


def _skipped(det: Detection2D) -> UnliftedTE:
    """A box its source keeps but will not have lifted (``Detection2D.skip_reason``), as an unlifted element."""
    c = te_class(det.class_id)
    return UnliftedTE(
        te_id=det.te_id or "",
        camera=det.camera,
        class_id=c.class_id,
        class_name=c.name,
        kind=det.element_kind,
        score=float(det.score),
        box=det.box,
        num_lidar_points=0,
        reason=str(det.skip_reason),
    )


class FrameLabeller:
    """Labels one frame at a time: load, boxes, image check, LiDAR, depth and lift."""

    def __init__(
        self,
        adapter: DatasetAdapter,
        boxes: BoxSource,
        depth: DepthBackend,
        fusion: FusionParams,
        timers: StageTimers,
        require_lidar: bool = False,
        strict_images: bool = False,
    ) -> None:
        self.adapter, self.boxes, self.depth, self.fusion, self.timers = adapter, boxes, depth, fusion, timers
        self.require_lidar = require_lidar  # True: a frame whose LiDAR file is missing is an error (else mono-only)
        self.strict_images = strict_images  # True: every image is decoded (else the structural check, images.py)

    def __call__(self, key: FrameKey) -> FrameRecord:
        return self.label(key)[0]

    def label(self, key: FrameKey) -> tuple[FrameRecord, Optional[Frame]]:
        """The frame's record, and the loaded frame (None when it could not be loaded)."""
        frame: Optional[Frame] = None
        try:
            with self.timers("load"):
                frame = self.adapter.load_frame(key)
            # one read and decode per camera image, shared by the detector and a dense depth network
            images = FrameImages(key.frame_token)
            with self.timers("boxes"):
                if getattr(self.boxes, "reads_images", False):
                    detections = self.boxes.boxes_for(frame, images=images)  # type: ignore[call-arg]
                else:
                    detections = self.boxes.boxes_for(frame)
            if detections is None:
                return make_record(key, frame, STATUS_NO_ANNOTATION, None, ()), frame
            with self.timers("image"):
                depth_decodes = getattr(self.depth, "reads_images", False)
                boxed = {d.camera for d in detections if not d.skip_reason} if depth_decodes else set()
                for view in frame.cameras:
                    if view.name in images:
                        continue  # decoded (and checked) for the detector
                    if view.name in boxed and self.depth.needs_image(frame, view):  # type: ignore[attr-defined]
                        images.bgr(view)  # the depth network's input, decoded once here (checked as it decodes)
                    else:
                        # a cut PNG / garbled JPEG has a valid header: the structure is checked (or decoded, strict)
                        check_image(view, key.frame_token, decode=self.strict_images)
            points = None
            lidar_status = LIDAR_MISSING
            if frame.lidar is not None:
                with self.timers("lidar"):
                    try:
                        points = frame.lidar.load()
                    except FrameError as exc:
                        # a sweep the dataset names but whose file is absent: lift from the image alone, flagged
                        # (any adapter: its loader raised for the LiDAR and the file is not there); an unreadable
                        # file stays an error
                        if self.require_lidar or exc.stage != "lidar" or os.path.lexists(frame.lidar.path):
                            raise
                        points = None
                if points is not None:
                    lidar_status = LIDAR_OK if len(points) else LIDAR_EMPTY
            skipped = tuple(_skipped(d) for d in detections if d.skip_reason)
            with self.timers("lift"):
                tes = lift_frame(frame, [d for d in detections if not d.skip_reason], self.depth, self.fusion, points, images)
            lifted = tuple(t for t in tes if not isinstance(t, UnliftedTE))
            unlifted = tuple(t for t in tes if isinstance(t, UnliftedTE)) + skipped
            return make_record(key, frame, STATUS_OK, None, lifted, unlifted, lidar_status), frame
        except FrameError as exc:
            return make_record(key, frame, STATUS_ERROR, str(exc), ()), frame
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
            # a malformed value an adapter or box source did not check: this frame's error, not its unit's
            # (the unit would fail the same way on every retry)
            msg = f"frame {key.frame_token}: malformed value ({type(exc).__name__}: {exc})"
            return make_record(key, frame, STATUS_ERROR, msg, ()), frame


LIDAR_OK, LIDAR_MISSING, LIDAR_EMPTY = "ok", "missing", "empty"  # FrameRecord.lidar_status


def make_record(
    key: FrameKey,
    frame: Optional[Frame],
    status: str,
    error: Optional[str],
    tes: tuple,
    unlifted: tuple = (),
    lidar_status: Optional[str] = None,
) -> FrameRecord:
    cameras: tuple[CameraRef, ...] = ()
    lidar_path = lidar_ts = pose = None
    if frame is not None:
        cameras = tuple(CameraRef(v.name, v.image_relpath, v.timestamp_us) for v in frame.cameras)
        if frame.lidar is not None:
            lidar_path, lidar_ts = frame.lidar.relpath, frame.lidar.timestamp_us
        if frame.cameras:
            pose = tuple(float(x) for x in frame.cameras[0].world_SE3_ego.matrix.reshape(-1))
    return FrameRecord(
        dataset=key.dataset,
        log=key.log,
        scene=key.scene,
        scene_token=key.scene_token,
        frame_token=key.frame_token,
        timestamp_us=key.timestamp_us,
        status=status,
        error=error,
        cameras=cameras,
        lidar_path=lidar_path,
        lidar_timestamp_us=lidar_ts,
        world_SE3_ego=pose,
        num_tes=len(tes),
        tes=tes,
        unlifted=unlifted,
        lidar_status=lidar_status,
    )


@dataclass
class FrameResult:
    """A labelled frame as it travels back from a worker: plain rows, cheap to pickle."""

    frame_token: str
    status: str
    error: Optional[str]
    row: dict  # the FrameRecord as ``to_row`` gives it
    component_rows: dict[str, Optional[dict]] = field(default_factory=dict)  # component name -> row (or None)
    seconds: dict[str, float] = field(default_factory=dict)  # stage -> seconds spent on this frame


def with_device(cfg: RunConfig, device: Optional[str]) -> RunConfig:
    """The config with its model stages on ``device`` (one GPU per worker process)."""
    if not device:
        return cfg
    return cfg.replace(detect={"device": device}, depth={"device": device})


def open_components(cfg: RunConfig) -> list[FrameComponent]:
    return [open_component(stage, run_config=cfg) for stage in cfg.stages if stage in COMPONENTS]


class Worker:
    """Opened sources + components; labels frames one at a time."""

    def __init__(self, cfg: RunConfig, device: Optional[str] = None, sources: Optional[Sources] = None) -> None:
        """``sources``: the (adapter, box source, depth backend) already opened for ``cfg`` (not for another device)."""
        cfg = with_device(cfg, device)
        adapter, boxes, depth = sources if sources is not None and not device else open_sources(cfg)
        self.components = open_components(cfg)
        self.labeller = FrameLabeller(
            adapter, boxes, depth, FusionParams(**vars(cfg.fusion)), StageTimers(), cfg.require_lidar, cfg.strict_images
        )

    def label(self, key: FrameKey) -> FrameResult:
        timers = StageTimers()
        self.labeller.timers = timers
        record, frame = self.labeller.label(key)
        rows = {}
        for comp in self.components:
            with timers(comp.name):
                row = comp.compute(frame, record)
                rows[comp.name] = None if row is None else to_row(row)
        with timers("rows"):
            row = to_row(record)
        return FrameResult(record.frame_token, record.status, record.error, row, rows, dict(timers.seconds))
