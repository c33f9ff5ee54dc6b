"""nuScenes v1.0 tables read directly (no nuscenes-devkit, which pins numpy<2).

Conventions converted here: calibrated_sensor is sensor -> ego (translation m, quaternion
w, x, y, z); ego_pose is ego -> global at that sample_data's timestamp; images are undistorted.
Frames are keyframes (samples), ordered by scene name then timestamp.

Where the nuScenes devkit (github.com/nutonomy/nuscenes-devkit, the specification) decides them:
- docs/schema_nuscenes.md l.33-35 and l.60-61: translation "in meters: x, y, z", rotation
  "as quaternion: w, x, y, z", camera_intrinsic a 3x3 (empty for sensors that are not cameras).
- python-sdk/nuscenes/nuscenes.py l.885-903 (NuScenesExplorer.map_pointcloud_to_image): a LiDAR
  point goes to the ego frame by the LiDAR's calibrated_sensor, to global by the ego_pose *of the
  LiDAR's sample_data*, back to the ego frame by the ego_pose *of the camera's sample_data*, then into
  the camera: two poses per frame (here: LidarSweep.world_SE3_ego and CameraView.world_SE3_ego, joined
  by Frame.cam_SE3_lidar); l.961 view_points(..., camera_intrinsic, normalize=True) is the pinhole.
- python-sdk/nuscenes/utils/data_classes.py l.257 (LidarPointCloud.from_file): a .pcd.bin is float32
  records of 5 (x, y, z, intensity, ring index), lidar_io.load_nuscenes_bin.
tests/test_nuscenes_golden.py checks a hand-written dataroot against those steps.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Sequence

from te_label.foundation.errors import DatasetError, FrameError
from te_label.foundation.geometry import SE3, GeometryError, PinholeCamera
from te_label.foundation.records import CameraView, Frame, FrameKey, LidarSweep
from te_label.io.datasets.lidar_io import load_nuscenes_bin
from te_label.io.datasets.values import confined, field, integer, numbers, unique_tokens, unit_quaternion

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
        raise DatasetError(
            f"{dataroot} holds several versions {candidates}; name one with --dataset-version (pipeline key version)"
        )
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
        for name, rows in tables.items():  # a duplicated token: two rows for one frame, or the last row wins
            unique_tokens(rows, self._table_path(name))
        for name, needed in _INDEX_FIELDS.items():
            self._require(tables[name], name, needed)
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
                    timestamp_us=self._timestamp(sample),
                )
            )
        keys.sort(key=lambda k: (k.scene, k.timestamp_us, k.frame_token))
        self._keys = keys

    def _require(self, rows: list[dict], name: str, needed: tuple[str, ...]) -> None:
        """The fields the index is built from; a row lacking one is a dataset error naming table, token and field."""
        for row in rows:
            missing = [k for k in needed if k not in row]
            if missing:
                raise DatasetError(f"{self._table_path(name)}: {name} {row.get('token')} has no field {missing[0]!r}")

    def _timestamp(self, sample: dict) -> int:
        t = sample["timestamp"]
        if isinstance(t, bool) or not isinstance(t, (int, float)):
            raise DatasetError(f"{self._table_path('sample')}: sample {sample['token']}: timestamp must be a number, got {t!r}")
        return int(t)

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
        table = self._table_path("ego_pose")
        row = self._poses.get(token)
        if row is None:
            raise FrameError(frame_token, f"ego_pose {token} is missing", table, "load")
        return self._se3(row, frame_token, table, f"ego_pose {token}")

    def _calib_row(self, sd: dict, frame_token: str) -> dict:
        token = sd["calibrated_sensor_token"]
        calib = self._calib.get(token)
        if calib is None:
            raise FrameError(
                frame_token,
                f"sample_data {sd['token']}: calibrated_sensor {token} is missing",
                self._table_path("sample_data"),
                "load",
            )
        return calib

    def _sensor_SE3(self, calib: dict, frame_token: str) -> SE3:
        # validated once per calibration row (a bad one fails every frame that uses it), then cached
        cached = self._sensor_SE3_of.get(calib["token"])
        if cached is None:
            table, what = self._table_path("calibrated_sensor"), f"calibrated_sensor {calib['token']}"
            cached = self._sensor_SE3_of[calib["token"]] = self._se3(calib, frame_token, table, what)
        return cached

    def _se3(self, row: dict, frame_token: str, table: Path, what: str) -> SE3:
        q = unit_quaternion(row, "rotation", frame_token, table, what)
        t = numbers(row, "translation", (3,), frame_token, table, what)
        try:
            return SE3.from_quat_wxyz(q, t)
        except GeometryError as exc:
            raise FrameError(frame_token, f"{what}: {exc}", table, "load") from None

    def load_frame(self, key: FrameKey) -> Frame:
        rows = self._sensor_rows.get(key.frame_token, {})
        sd_table = self._table_path("sample_data")
        views = []
        for channel in self.cameras:
            sd = rows.get(channel)
            if sd is None:
                raise FrameError(key.frame_token, f"no {channel} keyframe in sample_data", sd_table, "load")
            what = f"sample_data {sd['token']}"
            calib = self._calib_row(sd, key.frame_token)
            calib_table, calib_what = self._table_path("calibrated_sensor"), f"calibrated_sensor {calib['token']}"
            width_px = integer(sd, "width", key.frame_token, sd_table, what)
            height_px = integer(sd, "height", key.frame_token, sd_table, what)
            camera_key = (calib["token"], width_px, height_px)
            camera = self._camera_of.get(camera_key)  # validated and built once per calibration and image size
            if camera is None:
                try:
                    camera = PinholeCamera.from_K(
                        channel,
                        numbers(calib, "camera_intrinsic", (3, 3), key.frame_token, calib_table, calib_what),
                        width_px,
                        height_px,
                        self._sensor_SE3(calib, key.frame_token),
                    )
                except GeometryError as exc:
                    raise FrameError(key.frame_token, f"{calib_what}: {exc}", calib_table, "load") from None
                self._camera_of[camera_key] = camera
            relpath = field(sd, "filename", key.frame_token, sd_table, what)
            views.append(
                CameraView(
                    camera=camera,
                    image_path=confined(self.dataroot, relpath, key.frame_token, sd_table, what),
                    image_relpath=relpath,
                    timestamp_us=integer(sd, "timestamp", key.frame_token, sd_table, what),
                    world_SE3_ego=self._pose(field(sd, "ego_pose_token", key.frame_token, sd_table, what), key.frame_token),
                )
            )
        lidar = None
        sd = rows.get(LIDAR_CHANNEL)
        if sd is not None:
            what = f"sample_data {sd['token']}"
            relpath = field(sd, "filename", key.frame_token, sd_table, what)
            path = confined(self.dataroot, relpath, key.frame_token, sd_table, what)
            lidar = LidarSweep(
                name=LIDAR_CHANNEL,
                path=path,
                relpath=relpath,
                timestamp_us=integer(sd, "timestamp", key.frame_token, sd_table, what),
                ego_SE3_lidar=self._sensor_SE3(self._calib_row(sd, key.frame_token), key.frame_token),
                world_SE3_ego=self._pose(field(sd, "ego_pose_token", key.frame_token, sd_table, what), key.frame_token),
                load=functools.partial(load_nuscenes_bin, path, key.frame_token),
            )
        return Frame(key=key, cameras=tuple(views), lidar=lidar)


# the fields the index is built from (the others are checked where a frame is loaded, as that frame's error)
_INDEX_FIELDS = {
    "sample": ("token", "scene_token", "timestamp"),
    "sample_data": ("token", "sample_token", "calibrated_sensor_token"),
    "calibrated_sensor": ("token", "sensor_token"),
    "sensor": ("token", "channel"),
    "scene": ("token", "name", "log_token"),
}
