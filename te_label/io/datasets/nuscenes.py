"""nuScenes v1.0 tables read directly (no nuscenes-devkit, which pins numpy<2).

Conventions converted here: calibrated_sensor is sensor -> ego (translation m, quaternion
w, x, y, z); ego_pose is ego -> global at that sample_data's timestamp; images are undistorted.
Frames are keyframes (samples), ordered by scene name then timestamp.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from te_label.foundation.errors import DatasetError, FrameError
from te_label.foundation.geometry import SE3, GeometryError, PinholeCamera
from te_label.foundation.records import CameraView, Frame, FrameKey, LidarSweep
from te_label.io.datasets.lidar_io import load_nuscenes_bin

REQUIRED_TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "log")
LIDAR_CHANNEL = "LIDAR_TOP"


def find_version(dataroot: Path, version: str | None) -> str:
    if version:
        if not (dataroot / version).is_dir():
            raise DatasetError(f"not a nuScenes dataroot: {dataroot / version} does not exist")
        return version
    candidates = sorted(p.name for p in dataroot.glob("v1.0-*") if (p / "sample.json").is_file())
    if not candidates:
        raise DatasetError(
            f"not a nuScenes dataroot: {dataroot} has no v1.0-*/sample.json "
            "(expected <dataroot>/v1.0-trainval/, v1.0-mini/ or v1.0-test/)"
        )
    if len(candidates) > 1:
        raise DatasetError(f"{dataroot} holds several versions {candidates}; name one with --version")
    return candidates[0]


class NuScenesAdapter:
    name = "nuscenes"

    def __init__(
        self,
        dataroot: str | Path,
        version: str | None = None,
        cameras: Sequence[str] = ("CAM_FRONT",),
        scenes: Sequence[str] | None = None,
        **_: object,
    ) -> None:
        self.dataroot = Path(dataroot).expanduser().resolve()
        if not self.dataroot.is_dir():
            raise DatasetError(f"nuScenes dataroot does not exist: {self.dataroot}")
        self.version = find_version(self.dataroot, version)
        self.cameras = tuple(cameras)
        if not self.cameras:
            raise DatasetError("at least one camera must be selected")
        tables = {name: self._read_table(name) for name in REQUIRED_TABLES}
        channel_of_sensor = {s["token"]: s["channel"] for s in tables["sensor"]}
        known_channels = set(channel_of_sensor.values())
        missing = [c for c in (*self.cameras, LIDAR_CHANNEL) if c not in known_channels]
        if missing:
            raise DatasetError(f"{self._table_path('sensor')}: no sensor channel {missing} (has {sorted(known_channels)})")
        self._calib = {c["token"]: c for c in tables["calibrated_sensor"]}
        # validated once per calibrated_sensor (a log's calibration), not once per frame; failures are not kept
        self._sensor_SE3_of: dict[str, SE3] = {}
        self._camera_of: dict[tuple[str, int, int], PinholeCamera] = {}
        channel_of_calib = {c["token"]: channel_of_sensor.get(c["sensor_token"]) for c in tables["calibrated_sensor"]}
        self._poses = {p["token"]: p for p in tables["ego_pose"]}
        wanted = set(self.cameras) | {LIDAR_CHANNEL}
        # sample token -> channel -> sample_data row (keyframes only; sweeps are dropped at once)
        self._sensor_rows: dict[str, dict[str, dict]] = {}
        for sd in tables["sample_data"]:
            if not sd.get("is_key_frame", False):
                continue
            channel = channel_of_calib.get(sd["calibrated_sensor_token"])
            if channel in wanted:
                self._sensor_rows.setdefault(sd["sample_token"], {})[channel] = sd
        logs = {l["token"]: l for l in tables["log"]}
        scene_rows = {s["token"]: s for s in tables["scene"]}
        if scenes:
            names = {s["name"] for s in scene_rows.values()}
            unknown = sorted(set(scenes) - names)
            if unknown:
                raise DatasetError(f"{self._table_path('scene')}: unknown scenes {unknown}")
        keys = []
        for sample in tables["sample"]:
            scene = scene_rows.get(sample["scene_token"])
            if scene is None:
                raise DatasetError(
                    f"{self._table_path('sample')}: sample {sample['token']} names unknown scene {sample['scene_token']}"
                )
            if scenes and scene["name"] not in scenes:
                continue
            log = logs.get(scene["log_token"], {})
            keys.append(
                FrameKey(
                    dataset=self.name,
                    log=log.get("logfile", scene["log_token"]),
                    scene=scene["name"],
                    scene_token=scene["token"],
                    frame_token=sample["token"],
                    timestamp_us=int(sample["timestamp"]),
                )
            )
        keys.sort(key=lambda k: (k.scene, k.timestamp_us, k.frame_token))
        self._keys = keys

    def _table_path(self, name: str) -> Path:
        return self.dataroot / self.version / f"{name}.json"

    def _read_table(self, name: str) -> list[dict]:
        path = self._table_path(name)
        if not path.is_file():
            raise DatasetError(f"not a nuScenes dataroot: table {path} is missing")
        try:
            with path.open("rb") as fh:
                rows = json.load(fh)
        except (OSError, ValueError) as exc:
            raise DatasetError(f"nuScenes table {path} cannot be read: {exc}") from None
        if not isinstance(rows, list):
            raise DatasetError(f"nuScenes table {path} is not a JSON list")
        return rows

    def frame_keys(self) -> list[FrameKey]:
        return list(self._keys)

    def _pose(self, token: str, frame_token: str) -> SE3:
        row = self._poses.get(token)
        if row is None:
            raise FrameError(frame_token, f"ego_pose {token} is missing", self._table_path("ego_pose"), "load")
        try:
            return SE3.from_quat_wxyz(row["rotation"], row["translation"])
        except GeometryError as exc:
            raise FrameError(frame_token, f"ego_pose {token}: {exc}", self._table_path("ego_pose"), "load") from None

    def _sensor_SE3(self, calib: dict, frame_token: str) -> SE3:
        cached = self._sensor_SE3_of.get(calib["token"])
        if cached is not None:
            return cached
        try:
            pose = self._sensor_SE3_of[calib["token"]] = SE3.from_quat_wxyz(calib["rotation"], calib["translation"])
            return pose
        except GeometryError as exc:
            raise FrameError(
                frame_token, f"calibrated_sensor {calib['token']}: {exc}", self._table_path("calibrated_sensor"), "load"
            ) from None

    def load_frame(self, key: FrameKey) -> Frame:
        rows = self._sensor_rows.get(key.frame_token, {})
        views = []
        for channel in self.cameras:
            sd = rows.get(channel)
            if sd is None:
                raise FrameError(
                    key.frame_token, f"no {channel} keyframe in sample_data", self._table_path("sample_data"), "load"
                )
            calib = self._calib[sd["calibrated_sensor_token"]]
            camera_key = (calib["token"], int(sd["width"]), int(sd["height"]))
            camera = self._camera_of.get(camera_key)
            if camera is None:
                try:
                    camera = PinholeCamera.from_K(
                        channel,
                        np.asarray(calib["camera_intrinsic"], dtype=np.float64),
                        camera_key[1],
                        camera_key[2],
                        self._sensor_SE3(calib, key.frame_token),
                    )
                except GeometryError as exc:
                    raise FrameError(
                        key.frame_token,
                        f"calibrated_sensor {calib['token']}: {exc}",
                        self._table_path("calibrated_sensor"),
                        "load",
                    ) from None
                self._camera_of[camera_key] = camera
            views.append(
                CameraView(
                    camera=camera,
                    image_path=self.dataroot / sd["filename"],
                    image_relpath=sd["filename"],
                    timestamp_us=int(sd["timestamp"]),
                    world_SE3_ego=self._pose(sd["ego_pose_token"], key.frame_token),
                )
            )
        lidar = None
        sd = rows.get(LIDAR_CHANNEL)
        if sd is not None:
            path = self.dataroot / sd["filename"]
            lidar = LidarSweep(
                name=LIDAR_CHANNEL,
                path=path,
                relpath=sd["filename"],
                timestamp_us=int(sd["timestamp"]),
                ego_SE3_lidar=self._sensor_SE3(self._calib[sd["calibrated_sensor_token"]], key.frame_token),
                world_SE3_ego=self._pose(sd["ego_pose_token"], key.frame_token),
                load=functools.partial(load_nuscenes_bin, path, key.frame_token),
            )
        return Frame(key=key, cameras=tuple(views), lidar=lidar)
