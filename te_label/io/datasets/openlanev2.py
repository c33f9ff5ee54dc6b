"""OpenLane-V2 on its own: frames from the per-frame info files (subset_A or subset_B layout).

Layout: ``<dataroot>/<split>/<segment_id>/info/<timestamp>.json`` and the
images at the info's ``sensor.<camera>.image_path``, relative to the dataroot (the folder that
holds the split folders; a dataroot above it also works). Which files are frames and what their
annotation is lives in ``te_label.io.datasets.openlanev2_files``: a ``<timestamp>-ls.json`` (Map
Element Bucket) is the same frame as its ``<timestamp>.json`` and is read only where that file is
absent; an info file without ``annotation`` (the test split) gives ``openlanev2.annotation``
None (the frame is ``no_annotation``). ``subset`` (``A`` / ``B``) keeps the segments of the
official id ranges.

Conventions converted here:

- camera: ``sensor.<camera>.extrinsic`` is camera -> ego (3x3 ``rotation``, ``translation`` in
  m), ``intrinsic.K`` the 3x3 pinhole matrix (the devkit's perspective-view drawing,
  openlanev2/centerline/visualization/pv.py l.43-57 ``_project``: camera points are
  ``pinv(rotation) @ (p_ego - translation)``, kept where z > 0, then ``K``; golden test
  ``tests/test_olv2_layouts.py::test_lanes_land_where_the_devkit_draws_them``); the images are treated as undistorted (a non-zero
  ``distortion`` is ignored and passed on in ``Frame.metadata['openlanev2.distortion']``). The
  image size is read from the image's header.
- pose: ``pose`` is ego -> world at the front camera's time (``world_SE3_ego``).
- time: subset_B timestamps are microseconds (the CAM_FRONT timestamp); subset_A (Argoverse 2)
  timestamps are nanoseconds. A timestamp of 1e17 or more is read as nanoseconds and converted
  (``FrameKey.timestamp_us``, ``CameraView.timestamp_us``). The info's ``timestamp`` is the front
  camera's; another camera takes its own from its image name (``<timestamp>.jpg``), the frame's
  when that is not a number. The pose is the info's one pose for every camera.
- cameras: ``CAM_FRONT`` (the default) names the front camera of either subset (subset_B's
  CAM_FRONT, subset_A's ring_front_center), because OpenLane-V2 annotates TEs in the front camera
  only and the box source labels ``CAM_FRONT``; any camera key of the info's ``sensor`` also
  works by its own name. The image path keeps the real folder name.
- no LiDAR: frames have ``lidar = None``, so the lift uses the monocular reference only and every
  element says ``depth_source = mono`` (``lidar_path`` is null).

Keys: ``dataset`` ``openlanev2``; ``scene`` the segment id; ``scene_token`` the segment's
``meta_data.source_id`` (subset_B: the nuScenes scene token, so the OpenLane-V2 box source's check
passes; subset_A: the Argoverse 2 log id), the segment id when absent; ``log`` the same;
``frame_token`` ``<split>/<segment_id>/<timestamp>`` (the info file, stable and unique).
Frames are ordered by segment, then time. ``scenes`` selects segment ids; ``version`` selects a
split (``train``, ``val``, ``test``).

``Frame.metadata``: ``openlanev2.info_path``, ``openlanev2.annotation`` (the annotation in the
``<timestamp>.json`` form, for the ``topo`` stage; None when not annotated), ``openlanev2.segment_id``, ``openlanev2.source``, ``openlanev2.camera``
(the front camera's real name), ``openlanev2.distortion``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image, UnidentifiedImageError

from te_label.foundation.errors import DatasetError, FrameError
from te_label.foundation.geometry import SE3, GeometryError, PinholeCamera
from te_label.foundation.records import CameraView, Frame, FrameKey
from te_label.io.datasets.metadata import META_OLV2_ANNOTATION, META_OLV2_INFO_PATH
from te_label.io.datasets.openlanev2_files import SUBSET_RANGES, annotation_of, info_files, subset_of
from te_label.io.datasets.openlanev2_info import read_info

FRONT_ALIAS = "CAM_FRONT"
FRONT_CAMERAS = ("CAM_FRONT", "ring_front_center")  # subset_B, subset_A
NS_THRESHOLD = 10**17


def _image_timestamp_us(relpath: str, default_us: int) -> int:
    """A camera's own time from its image name (subset_A: ``.../image/<camera>/<ns>.jpg``), else the frame's."""
    try:
        return timestamp_us(int(Path(relpath).stem))
    except ValueError:
        return default_us


def timestamp_us(raw: int) -> int:
    """An OpenLane-V2 timestamp in microseconds (subset_A's are nanoseconds)."""
    raw = int(raw)
    return raw // 1000 if raw >= NS_THRESHOLD else raw


class OpenLaneV2Adapter:
    name = "openlanev2"

    def __init__(
        self,
        dataroot: str | Path,
        version: str | None = None,
        cameras: Sequence[str] = (FRONT_ALIAS,),
        scenes: Sequence[str] | None = None,
        subset: str | None = None,
        **_: object,
    ) -> None:
        self.dataroot = Path(dataroot).expanduser().resolve()
        if not self.dataroot.is_dir():
            raise DatasetError(f"OpenLane-V2 dataroot does not exist: {self.dataroot}")
        self.cameras = tuple(cameras)
        if not self.cameras:
            raise DatasetError("at least one camera must be selected")
        self.subset = None if subset is None else str(subset).upper().removeprefix("SUBSET_")
        if self.subset is not None and self.subset not in SUBSET_RANGES:
            raise DatasetError(f"OpenLane-V2 subset must be A or B, got {subset!r}")
        self._paths: dict[str, tuple[Path, Path]] = {}  # frame_token -> (info path, its dataroot)
        by_segment: dict[tuple[str, str], list[tuple[int, Path]]] = {}
        for f in info_files(self.dataroot):
            if version and f.split != version:
                continue
            if scenes and f.segment not in scenes:
                continue
            if self.subset and subset_of(f.segment) != self.subset:
                continue
            by_segment.setdefault((f.split, f.segment), []).append((f.timestamp, f.path))
        if not by_segment:
            what = f" in split {version!r}" if version else ""
            what += f" for segments {list(scenes)}" if scenes else ""
            what += f" of subset_{self.subset}" if self.subset else ""
            raise DatasetError(
                f"not an OpenLane-V2 dataroot: no <split>/<segment>/info/<timestamp>.json (or <timestamp>-ls.json){what} under {self.dataroot}"
            )
        if scenes:
            unknown = sorted(set(scenes) - {seg for _, seg in by_segment})
            if unknown:
                raise DatasetError(f"{self.dataroot}: unknown OpenLane-V2 segments {unknown}")
        keys = []
        for (split, segment), items in by_segment.items():
            items.sort()
            first = read_info(items[0][1], f"{split}/{segment}/{items[0][0]}", "load")
            source_id = str((first.get("meta_data") or {}).get("source_id") or segment)
            for ts, path in items:
                token = f"{split}/{segment}/{ts}"
                self._paths[token] = (path, path.parents[3])
                keys.append(FrameKey(self.name, source_id, segment, source_id, token, timestamp_us(ts)))
        keys.sort(key=lambda k: (k.scene, k.timestamp_us, k.frame_token))
        self._keys = keys

    def frame_keys(self) -> list[FrameKey]:
        return list(self._keys)

    def _camera_key(self, sensors: dict, name: str) -> str:
        if name in sensors:
            return name
        if name == FRONT_ALIAS:
            for cand in FRONT_CAMERAS:
                if cand in sensors:
                    return cand
        raise KeyError(name)

    def load_frame(self, key: FrameKey) -> Frame:
        token = key.frame_token
        try:
            path, root = self._paths[token]
        except KeyError:
            raise FrameError(token, "not a frame of this OpenLane-V2 dataroot", self.dataroot, "load") from None
        info = read_info(path, token, "load")
        sensors = info.get("sensor")
        if not isinstance(sensors, dict):
            raise FrameError(token, "OpenLane-V2 info has no sensor object", path, "load")
        try:
            pose = info["pose"]
            world_SE3_ego = SE3(np.asarray(pose["rotation"], dtype=np.float64), np.asarray(pose["translation"], dtype=np.float64))
        except (KeyError, TypeError, ValueError, GeometryError) as exc:
            raise FrameError(token, f"pose (ego -> world) is missing or not a rigid transform: {exc}", path, "load") from None
        ts_us = timestamp_us(info.get("timestamp", path.stem))
        views = []
        front_name = None
        distortion = None
        for name in self.cameras:
            try:
                cam_key = self._camera_key(sensors, name)
            except KeyError:
                raise FrameError(
                    token, f"no camera {name!r} in the info's sensor object (has {sorted(sensors)})", path, "load"
                ) from None
            cam = sensors[cam_key]
            try:
                relpath = str(cam["image_path"])
                ext = cam["extrinsic"]
                ego_SE3_cam = SE3(np.asarray(ext["rotation"], dtype=np.float64), np.asarray(ext["translation"], dtype=np.float64))
                K = np.asarray(cam["intrinsic"]["K"], dtype=np.float64)
            except (KeyError, TypeError, ValueError, GeometryError) as exc:
                raise FrameError(
                    token, f"{cam_key} calibration (camera -> ego extrinsic, K) is missing or invalid: {exc}", path, "load"
                ) from None
            image_path = root / relpath
            try:
                with Image.open(image_path) as im:
                    width, height = im.size
            except FileNotFoundError:
                raise FrameError(token, f"{cam_key} image is missing", image_path, "image") from None
            except (UnidentifiedImageError, OSError) as exc:
                raise FrameError(token, f"{cam_key} image cannot be decoded: {exc}", image_path, "image") from None
            try:
                camera = PinholeCamera.from_K(name, K, width, height, ego_SE3_cam)
            except GeometryError as exc:
                raise FrameError(token, f"{cam_key} intrinsics: {exc}", path, "load") from None
            if cam_key in FRONT_CAMERAS:
                front_name = cam_key
                distortion = cam["intrinsic"].get("distortion")
            views.append(
                CameraView(
                    camera=camera,
                    image_path=image_path,
                    image_relpath=relpath,
                    timestamp_us=ts_us if cam_key in FRONT_CAMERAS else _image_timestamp_us(relpath, ts_us),
                    world_SE3_ego=world_SE3_ego,
                )
            )
        meta = info.get("meta_data") or {}
        metadata = {
            META_OLV2_INFO_PATH: str(path),
            META_OLV2_ANNOTATION: annotation_of(info, path),  # None: not annotated (the test split)
            "openlanev2.segment_id": str(info.get("segment_id", key.scene)),
            "openlanev2.source": meta.get("source"),
            "openlanev2.camera": front_name,
            "openlanev2.distortion": distortion,
        }
        return Frame(key=key, cameras=tuple(views), lidar=None, metadata=metadata)
