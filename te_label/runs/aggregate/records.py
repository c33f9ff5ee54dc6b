"""The aggregate table: one row per frame (joined to the frames table on ``frame_token``).

Written to ``RUN/aggregate/<frames shard file name>``; the Arrow schema is derived from these
frozen records (``te_label.foundation.records.arrow.schema_of``) and checked in as
``schemas/aggregate.v{AGGREGATE_SCHEMA_VERSION}.json``. Regenerate it after changing a record with
``python -c "from te_label.runs.aggregate.records import write_aggregate_schema as w; w('schemas')"``
and bump the version when old files can no longer be read.

Per element, the ``center_*`` fields are the frames shard's single-frame centers (kept as they
were); the ``agg_center_*`` fields are the track's one position re-expressed in this frame's
camera, ego (at the camera's time), LiDAR (at the sweep's time) and world frames.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from te_label.foundation.records.arrow import schema_of, schema_to_json
from te_label.foundation.records.te3d import Vec3
from te_label.pipeline.run_folder import AGGREGATE_DIR  # noqa: F401 (the folder name, owned by RunFolder; re-exported)

AGGREGATE_TABLE = "aggregate"
AGGREGATE_SCHEMA_VERSION = "2"  # 2: elements gained error_bound_90_m and quality
AGGREGATE_SCHEMA_FILE = f"{AGGREGATE_TABLE}.v{AGGREGATE_SCHEMA_VERSION}.json"

# how a track's position was estimated
METHOD_LIDAR = "lidar-fused"  # quality-weighted fusion of the track's LiDAR-supported observations
METHOD_TRIANGULATED = "triangulated"  # rays of the moving camera (with the monocular depths as a weak prior)
METHOD_MONO = "mono-fused"  # several mono observations, baseline/parallax too small to triangulate
METHOD_SINGLE = "single-frame"  # the frames shard's own center (see ``fallback``)
METHODS = (METHOD_LIDAR, METHOD_TRIANGULATED, METHOD_MONO, METHOD_SINGLE)

# why an element or a frame keeps its single-frame estimate
FALLBACK_NO_POSE = "no_pose"  # the frame has no (valid) world_SE3_ego
FALLBACK_ONE_FRAME_SCENE = "one_frame_scene"  # the scene/log has a single frame with a pose
FALLBACK_SINGLE_OBSERVATION = "single_observation"  # the track was seen once

# where the camera model (rays, camera/LiDAR frames) came from
CALIB_ADAPTER = "adapter"  # the run's dataset adapter (RUN/config.json dataroot)
CALIB_SHARD_FIT = "shard-fit"  # fitted from the shard's own center_cam_m / center_ego_m pairs
CALIB_NONE = "none"  # no rays: association by 3D proximity only, no triangulation

ROLE_SUPPORTING, ROLE_UNUSED, ROLE_OUTLIER = "supporting", "unused", "outlier"

# a track's quality flag (te_label.runs.aggregate.estimate): ok | inconsistent (its observations disagree:
# flagged, not averaged) | mono (no LiDAR-supported observation) | single (seen once)
QUALITY_OK, QUALITY_INCONSISTENT, QUALITY_MONO, QUALITY_SINGLE = "ok", "inconsistent", "mono", "single"

LIGHT_STATES = {0: "unknown", 1: "red", 2: "green", 3: "yellow"}  # class id -> state


@dataclass(frozen=True)
class AggregatedTE:
    """One element of one frame after aggregation over its scene (or log)."""

    te_id: str  # as in the frames shard
    camera: str
    class_id: int  # the frame's own class
    kind: str  # traffic_light | road_sign
    track_id: Optional[int]  # unique within the scene (log for NAVSIM); None when the frame has no pose
    method: str  # lidar-fused | triangulated | mono-fused | single-frame
    fallback: Optional[str]  # no_pose | one_frame_scene | single_observation (method single-frame), else None
    role: str  # supporting (the position rests on it) | unused (a mono one of a lidar-fused track) | outlier (rejected by the robust fit)
    center_cam_m: Vec3  # single-frame centers, as in the frames shard
    center_ego_m: Vec3
    center_lidar_m: Optional[Vec3]
    agg_center_cam_m: Optional[Vec3]  # the track's position in this frame; None without a camera model
    agg_center_ego_m: Vec3
    agg_center_lidar_m: Optional[Vec3]  # None without the LiDAR pose of the frame
    agg_center_world_m: Optional[Vec3]  # None when the frame has no pose
    uncertainty_m: float  # 1-sigma along the worst axis of the position's covariance (inflated by the spread)
    spread_m: Optional[float]  # RMS distance of the supporting single-frame centers from the position
    residual_m: Optional[float]  # RMS perpendicular distance of the position from the supporting rays
    baseline_m: Optional[float]  # largest distance between the supporting camera centers
    parallax_deg: Optional[float]  # largest angle between the supporting rays
    num_observations: int  # observations in the track
    num_supporting: int  # observations the position rests on (inliers of its method)
    num_lidar_supporting: int  # LiDAR-supported ones among them
    raw_state: Optional[str]  # lights: the frame's state (red / yellow / green / unknown); None for signs
    smoothed_state: Optional[str]  # lights: the Viterbi state of the track at this observation
    smoothed_class_id: int  # lights: the smoothed state's class id; signs: the track's majority class
    error_bound_90_m: Optional[float] = None  # 90% bound of the position's 3D error (metres)
    quality: Optional[str] = None  # ok | inconsistent | mono | single (see QUALITY_*)


@dataclass(frozen=True)
class AggregateFrame:
    """One row per frame of the frames shard."""

    frame_token: str
    dataset: str
    log: str
    scene: str
    scene_token: str
    timestamp_us: int
    status: str  # the frames shard's status (ok | no_annotation | error)
    fallback: Optional[str]  # no_pose | one_frame_scene: every element keeps its single-frame estimate
    calibration: str  # adapter | shard-fit | none (the camera model used for this frame's rays)
    num_tes: int
    tes: tuple[AggregatedTE, ...]


AGGREGATE_SCHEMA = schema_of(AggregateFrame)


def aggregate_schema_json() -> dict:
    return {"table": AGGREGATE_TABLE, "schema_version": AGGREGATE_SCHEMA_VERSION, **schema_to_json(AGGREGATE_SCHEMA)}


def write_aggregate_schema(folder: Path) -> Path:
    path = Path(folder) / AGGREGATE_SCHEMA_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(aggregate_schema_json(), indent=2) + "\n")
    return path
