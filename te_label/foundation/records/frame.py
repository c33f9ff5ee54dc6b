"""Typed frames as adapters yield them: key, cameras, LiDAR sweep; sensors load lazily."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

import numpy as np

from te_label.foundation.geometry import SE3, PinholeCamera


@dataclass(frozen=True)
class FrameKey:
    dataset: str
    log: str
    scene: str
    scene_token: str
    frame_token: str
    timestamp_us: int


@dataclass(frozen=True, eq=False)
class CameraView:
    """One camera image of a frame with its calibration and the ego pose at the camera's time."""

    camera: PinholeCamera
    image_path: Path  # absolute
    image_relpath: str  # as the dataset names it (relative to the dataroot)
    timestamp_us: int
    world_SE3_ego: SE3

    @property
    def name(self) -> str:
        return self.camera.name


@dataclass(frozen=True, eq=False)
class LidarSweep:
    """A LiDAR sweep; ``load()`` returns the (N, >=3) points in the sensor's own frame (metres)."""

    name: str
    path: Path
    relpath: str
    timestamp_us: int
    ego_SE3_lidar: SE3
    world_SE3_ego: SE3  # ego pose at the sweep's time
    load: Callable[[], np.ndarray] = field(repr=False)


@dataclass(frozen=True, eq=False)
class Frame:
    key: FrameKey
    cameras: tuple[CameraView, ...]
    lidar: Optional[LidarSweep] = None
    # dataset-specific facts an adapter passes on as they are (e.g. NAVSIM traffic_lights,
    # a nuScenes scene description); typed consumers read them by documented keys
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def camera(self, name: str) -> CameraView:
        for view in self.cameras:
            if view.name == name:
                return view
        raise KeyError(f"frame {self.key.frame_token} has no camera {name!r} (has {[c.name for c in self.cameras]})")

    def cam_SE3_lidar(self, camera_name: str) -> SE3:
        """LiDAR -> ego(t_lidar) -> world -> ego(t_cam) -> camera."""
        if self.lidar is None:
            raise ValueError(f"frame {self.key.frame_token} has no LiDAR sweep")
        view = self.camera(camera_name)
        world_SE3_lidar = self.lidar.world_SE3_ego.compose(self.lidar.ego_SE3_lidar)
        world_SE3_cam = view.world_SE3_ego.compose(view.camera.ego_SE3_cam)
        return world_SE3_cam.inverse().compose(world_SE3_lidar)
