"""The lifted traffic element and the per-frame shard row."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from te_label.foundation.records.boxes import Box2D

Vec3 = tuple[float, float, float]

STATUS_OK = "ok"
STATUS_NO_ANNOTATION = "no_annotation"
STATUS_ERROR = "error"

DEPTH_LIDAR = "lidar"
DEPTH_MONO = "mono"


@dataclass(frozen=True)
class TrafficElement3D:
    """One traffic element lifted to 3D. Centers are in metres in the named frame."""

    te_id: str
    camera: str
    class_id: int
    class_name: str
    kind: str  # traffic_light | road_sign
    score: float
    box: Box2D
    center_u_px: float
    center_v_px: float
    depth_m: float  # chosen z-depth of the box center in the camera frame
    depth_source: str  # lidar | mono
    reference_depth_m: Optional[float]  # monocular reference (z-depth)
    reference_source: str  # depth backend name
    lidar_depth_m: Optional[float]  # LiDAR depth closest to the reference, before the tolerance test
    num_lidar_points: int  # LiDAR points projecting inside the box (z > min depth)
    num_support_points: int  # points that formed the chosen LiDAR depth (0 when mono)
    center_cam_m: Vec3
    center_lidar_m: Optional[Vec3]
    center_ego_m: Vec3
    # dense depth backends: both samples of the map (z-depth, metres); None for size-prior / none
    reference_center_depth_m: Optional[float] = None  # bilinear at the box center
    reference_box_depth_m: Optional[float] = None  # median over the inner box (half its width and height)
    # the robust fusion rule (None for the other rules): a 90% bound of the 3D center error (metres,
    # calibrated per range bin, te_label.stages.lift.uncertainty) and how the depth was chosen
    error_bound_90_m: Optional[float] = None
    depth_quality: Optional[str] = None  # lidar | lidar-ambiguous (another surface was plausible) | mono-fallback | mono


UNLIFTED_NO_LIDAR = "no_lidar_support"


@dataclass(frozen=True)
class UnliftedTE:
    """A box that was not lifted: no reference depth (depth backend ``none``) and no LiDAR support.

    Reported in the frame's ``unlifted`` list instead of being guessed (``tes`` and ``num_tes``
    count lifted elements only). ``lift_frame`` returns these in detection order among the
    lifted elements; the labeller files them under ``unlifted``.
    """

    te_id: str
    camera: str
    class_id: int
    class_name: str
    kind: str
    score: float
    box: Box2D
    num_lidar_points: int  # LiDAR points projecting inside the box (z > min depth)
    reason: str  # no_lidar_support; or from the box source: box_zero_area, box_not_finite, box_outside_image


@dataclass(frozen=True)
class CameraRef:
    camera: str
    image_path: str  # relative to the dataroot
    timestamp_us: int


@dataclass(frozen=True)
class FrameRecord:
    """One shard row: a frame, its status, and its lifted traffic elements."""

    dataset: str
    log: str
    scene: str
    scene_token: str
    frame_token: str
    timestamp_us: int
    status: str  # ok | no_annotation | error
    error: Optional[str]
    cameras: tuple[CameraRef, ...]
    lidar_path: Optional[str]
    lidar_timestamp_us: Optional[int]
    world_SE3_ego: Optional[tuple[float, ...]]  # 4x4 row-major, ego pose at the first camera's time
    num_tes: int
    tes: tuple[TrafficElement3D, ...]
    unlifted: tuple[UnliftedTE, ...] = ()  # boxes reported but not lifted (depth backend none, no LiDAR support)
    # the frame names a LiDAR sweep whose file is missing: its elements were lifted from the image alone
    # (mono-only; with --require-lidar such a frame is an error instead)
    lidar_missing: bool = False
