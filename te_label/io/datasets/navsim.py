"""NAVSIM / OpenScene logs read directly (no navsim or nuplan-devkit).

Layout under the dataroot (the folder holding ``navsim_logs/`` and ``sensor_blobs/``)::

    navsim_logs/<split>/<log_name>.pkl          a list of frame dicts at 2 Hz
    sensor_blobs/<split>/<log_name>/CAM_F0/<token>.jpg   (and CAM_L0..L2, CAM_R0..R2, CAM_B0; 1920x1080)
    sensor_blobs/<split>/<log_name>/MergedPointCloud/<token>.pcd

``<split>`` is the adapter's ``version`` (``--dataset-version``: ``mini``, ``trainval``, ``test``,
...); by default the only split present under ``navsim_logs/``.

Conventions converted here:

- Ego frame: NAVSIM's, with its origin at the **centre of the rear axle**; x forward, y left,
  z up (the same axes as te-label's ego frame).
- LiDAR: ``MergedPointCloud`` is the merged cloud of the five LiDARs, already in the ego frame
  (the NAVSIM maintainers, navsim issue #71), so the sweep's ``ego_SE3_lidar`` is the identity.
  Fields x, y, z, intensity, ring, lidar_info (NAVSIM's dataclass comment calls the sixth
  ``lidar_id``; read with pypcd4); ``load()`` returns x, y, z first, then the other fields present.
  Image and .pcd file names are nuPlan's sensor tokens, not frame tokens.
- Cameras: ``sensor2lidar_rotation`` (3x3) / ``sensor2lidar_translation`` are, despite the name,
  nuPlan's camera -> **ego** extrinsic copied unchanged: OpenScene's writer fills them from nuPlan's
  camera table (OpenDriveLab/OpenScene DriveEngine/process_data/helpers/nuplan_cameras_utils.py:33-35
  and 90-91), whose translation/rotation are "relative to the ego vehicle coordinate frame"
  (motional/nuplan-devkit docs/nuplan_schema.md, table ``camera``). NAVSIM loads them as they are
  (autonomousvision/navsim navsim/common/dataclasses.py:82-85) and projects the ego-frame merged
  cloud with them alone, ``p_cam = R^-1 (p - t)`` (navsim/visualization/camera.py:288-299). So
  ``ego_SE3_cam = sensor2lidar`` here too. Camera frame: OpenCV (x right, y down, z forward).
- ``lidar2ego_*`` (nuPlan's lidar table, create_openscene_metadata.py:142-148) is *not* applied:
  no official consumer reads it with the merged cloud. It is only checked: a log whose
  ``lidar2ego`` is not the identity gets one warning (naming the log and the values), and the
  adapter lists it in ``lidar2ego_notes``.
- Intrinsics and lens distortion: ``cam_intrinsic`` is the 3x3 K; ``distortion`` is nuPlan's
  (k1, k2, p1, p2, k3), radial-tangential as OpenCV's (nuplan_cameras_utils.py:36, 92-93;
  nuplan_schema.md: "Caltech model (k1, k2, p1, p2, k3)"). nuPlan images are stored raw,
  distorted, so the camera model applies it (``PinholeCamera.distortion``): LiDAR points are
  projected through it and box centers are undistorted before they are lifted. (NAVSIM's own
  visualisation ignores it; near the image corners that is ~300 px.) A frame without
  ``distortion`` (or with all zeros) is a pinhole camera. Images are taken to be 1920x1080
  (``image_size_px``); an image of another size is a frame error.
- Poses: NAVSIM has **one** pose per frame (``ego2global_rotation`` w, x, y, z and
  ``ego2global_translation``, ego -> global); all cameras and the LiDAR share it, and their
  timestamps are the frame's ``timestamp`` (microseconds).
- ``traffic_lights`` (a list of ``(lane_connector_id, is_red)``, no positions) is passed on as
  it is in ``Frame.metadata["traffic_lights"]``; the ``navsim-meta`` stage writes it (with
  ``log_name``, ``map_location`` and ``driving_command``) to the ``navsim`` component table.

Pickle safety: pickles execute code when loaded. This adapter loads pickles only from
``<dataroot>/navsim_logs/<split>/`` of the dataroot the user names; a pickle (or a log name)
whose resolved path lies outside the dataroot (a symlink, ``..``) is refused before it is
opened, and the unpickler resolves only the globals that plain frame dicts with numpy arrays
need (numpy array/scalar reconstruction, ``collections.OrderedDict``); any other global is refused
with a DatasetError naming the pickle and the global. Sensor paths named in a pickle must stay under
``sensor_blobs/<split>/`` (checked lexically: no absolute path, no ``..``; blob folders may be symlinks).

Selection: ``logs`` (log names, i.e. pickle stems; only those pickles are read), ``tokens``
(frame tokens, or a path to a token-list file: one token per line, ``#`` comments), and
``scenes`` (entries matched against log names, scene names, scene tokens and frame tokens;
entries are OR-ed; ``te-label run --log/--tokens`` arrive here). The three selections AND.
Frames are ordered by log, then time.

Large splits: the adapter keeps an index of keys only, cached as JSON per pickle, and reads a
frame's dict when it is labelled (``te_label.io.datasets.navsim_index``); a warm index lets
``tokens`` read only the pickles that hold them.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from te_label.foundation.errors import ConfigError, DatasetError, FrameError
from te_label.foundation.geometry import SE3, GeometryError, PinholeCamera, quat_wxyz_to_rotation
from te_label.foundation.records import CameraView, Frame, FrameKey, LidarSweep
from te_label.io.datasets.lidar_io import check_points
from te_label.io.datasets.navsim_index import LogFrames, default_cache_dir, index_log
from te_label.io.datasets.safe_pickle import RestrictedUnpickler
from te_label.io.datasets.values import MAX_LIDAR_BYTES, duplicate_token, regular_file

NAVSIM_CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
DEFAULT_CAMERAS = ("CAM_F0",)
LIDAR_NAME = "MergedPointCloud"
IMAGE_SIZE_PX = (1920, 1080)
LOGS_DIR = "navsim_logs"
BLOBS_DIR = "sensor_blobs"

# metadata keys this adapter fills (Frame.metadata)
META_TRAFFIC_LIGHTS = "traffic_lights"
META_LOG_NAME = "log_name"
META_MAP_LOCATION = "map_location"
META_DRIVING_COMMAND = "driving_command"
META_PICKLE = "pickle_path"

# -- pickles ---------------------------------------------------------------------------------

# "module.name" globals a NAVSIM frame pickle may reference (numpy 1.x and 2.x spellings)
_ALLOWED_GLOBALS = frozenset(
    {
        "numpy.core.multiarray._reconstruct",
        "numpy._core.multiarray._reconstruct",
        "numpy.core.multiarray.scalar",
        "numpy._core.multiarray.scalar",
        "numpy.core.numeric._frombuffer",
        "numpy._core.numeric._frombuffer",
        "numpy.ndarray",
        "numpy.dtype",
        "collections.OrderedDict",
        "builtins.set",
        "builtins.frozenset",
        "builtins.complex",
        "_codecs.encode",  # bytes in protocol-2 pickles
    }
)


def load_frame_pickle(path: Path, dataroot: Path) -> list[dict]:
    """The frame dicts of one log pickle; refuses a pickle outside ``dataroot`` before opening it."""
    root = Path(dataroot).resolve()
    resolved = Path(path).resolve()
    if not resolved.is_relative_to(root):
        raise DatasetError(
            f"refusing to load NAVSIM pickle {path}: it resolves to {resolved}, outside the dataroot {root} "
            "(pickles execute code when loaded; te-label loads them only from the dataroot you name: "
            "if the logs really live there, name that folder as the dataroot)"
        )
    try:
        with resolved.open("rb") as fh:
            frames = RestrictedUnpickler(
                fh,
                resolved,
                _ALLOWED_GLOBALS,
                "NAVSIM pickle",
                "te-label resolves only numpy array/scalar reconstruction and OrderedDict in frame pickles; "
                "a pickle that needs more may execute code",
            ).load()
    except DatasetError:
        raise
    except FileNotFoundError:
        raise DatasetError(f"NAVSIM pickle {path} does not exist") from None
    except Exception as exc:  # noqa: BLE001 - truncated/garbled pickles raise many kinds
        raise DatasetError(f"NAVSIM pickle {path} cannot be read: {type(exc).__name__}: {exc}") from None
    if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
        raise DatasetError(f"NAVSIM pickle {path} does not hold a list of frame dicts (got {type(frames).__name__})")
    return frames


def read_token_file(path: str | Path) -> tuple[str, ...]:
    """Frame tokens of a token-list file: one per line; blank lines and ``#`` comments ignored."""
    p = Path(path).expanduser()
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"token-list file does not exist: {p}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"token-list file {p} cannot be read: {exc}") from None
    tokens = tuple(t for t in (line.split("#", 1)[0].strip() for line in text.splitlines()) if t)
    if not tokens:
        raise ConfigError(f"token-list file {p} holds no token")
    return tokens


# -- LiDAR -----------------------------------------------------------------------------------


def _pcd_header(data: bytes) -> tuple[list[str], int]:
    """The header lines of a .pcd (comments and blank lines skipped, as pypcd4 does) and the offset of its body."""
    lines: list[str] = []
    pos = 0
    while pos < len(data) and len(lines) < 16:
        nl = data.find(b"\n", pos)
        end = len(data) if nl < 0 else nl + 1
        line = data[pos:end].decode("utf-8", errors="replace").strip()
        pos = end
        if line and not line.startswith("#"):
            lines.append(line)
            if line.startswith("DATA"):
                break
    return lines, pos


def _check_pcd_counts(meta: Any, body_bytes: int, rows: Optional[int], frame_token: str, path: Path) -> None:
    """FrameError unless the body holds the points the header declares (see ``load_merged_pcd``).

    ``rows``: the rows an ascii body parsed to (None before the body is parsed, and for binary).
    """
    declared, width, height = int(meta.points), int(meta.width), int(meta.height)
    if declared != width * height:
        raise FrameError(
            frame_token,
            f"LiDAR .pcd header is inconsistent: POINTS {declared} but WIDTH x HEIGHT = {width} x {height} = {width * height}",
            path,
            "lidar",
        )
    encoding = getattr(meta.data, "value", meta.data)
    if encoding == "binary":
        record = meta.build_dtype().itemsize
        need = declared * record
        if body_bytes < need:
            raise FrameError(
                frame_token,
                f"LiDAR .pcd holds fewer points than its header says: POINTS {declared} ({need} B of {record} B "
                f"records) but the body has {body_bytes} B ({body_bytes // record} whole points)",
                path,
                "lidar",
            )
        # more bytes than POINTS records: ignored, as nuPlan's reader does (pointcloud.py L143, see load_merged_pcd)
    elif encoding == "ascii" and rows is not None and rows != declared:
        raise FrameError(
            frame_token,
            f"LiDAR .pcd holds {'fewer' if rows < declared else 'more'} points than its header says: "
            f"POINTS {declared} but its ascii body has {rows} rows",
            path,
            "lidar",
        )


def load_merged_pcd(path: Path, frame_token: str) -> np.ndarray:
    """A NAVSIM ``MergedPointCloud`` .pcd as (N, >=3) float64: x, y, z, then its other fields.

    The header's point count is checked against the body, as nuPlan's reader does for binary files
    (NAVSIM loads the cloud with ``LidarPointCloud.from_buffer(..., "pcd")``, autonomousvision/navsim
    navsim/common/dataclasses.py L132 at 0a380a9, which is ``PointCloud.parse`` via
    nuplan/database/utils/pointclouds/lidar.py L106-115): it reads exactly ``POINTS`` records and
    fails on fewer ("Incomplete pointcloud stream", motional/nuplan-devkit
    nuplan/database/utils/pointclouds/pointcloud.py L144-148 at e924167), while bytes after them are
    ignored ("There is garbage data at the end of the stream, usually all b'\\x00'", L143). pypcd4 alone
    would return fewer points from a short body, i.e. an ``ok`` row lifted from part of the cloud.
    So: a binary body shorter than ``POINTS`` records is this frame's error (naming the counts);
    trailing bytes after them are accepted and ignored, as the official reader does. That reader
    refuses any ``DATA`` but binary (pointcloud.py L140-141); nuPlan reads ascii .pcd only in
    ``pcd_to_numpy`` (lidar.py L20-56), which takes every body line and never reads ``POINTS``. te-label
    reads ascii too (pypcd4); here an ascii body with another row count than ``POINTS`` is an error both
    ways (a cut file, or rows the header does not count: no benign cause is known). ``POINTS``
    must equal ``WIDTH * HEIGHT`` (the PCD format's definition). binary_compressed: pypcd4 checks
    the decompressed size against the one the file states.
    """
    import io

    from pypcd4 import MetaData, PointCloud

    path = Path(path)
    regular_file(path, frame_token, "lidar", "LiDAR file", MAX_LIDAR_BYTES)  # a FIFO would block, a huge file is refused
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FrameError(frame_token, "LiDAR file is missing", path, "lidar") from None
    except OSError as exc:
        raise FrameError(frame_token, f"LiDAR file cannot be read: {exc}", path, "lidar") from None
    try:
        lines, body_at = _pcd_header(data)
        meta = MetaData.parse_header(lines)
    except Exception as exc:  # noqa: BLE001 - pypcd4's header model raises ValueError / pydantic errors
        raise FrameError(frame_token, f"LiDAR file has no valid PCD header: {type(exc).__name__}: {exc}", path, "lidar") from None
    _check_pcd_counts(meta, len(data) - body_at, None, frame_token, path)  # before pypcd4 slices a short body
    try:
        pc = PointCloud.from_fileobj(io.BytesIO(data))  # type: ignore[arg-type]
    except Exception as exc:  # noqa: BLE001 - pypcd4 raises ValueError, struct/lzf errors, ... on bad files
        raise FrameError(frame_token, f"LiDAR file cannot be read as PCD: {type(exc).__name__}: {exc}", path, "lidar") from None
    _check_pcd_counts(meta, len(data) - body_at, len(pc.pc_data), frame_token, path)
    fields = tuple(pc.fields)
    missing = [f for f in ("x", "y", "z") if f not in fields]
    if missing:
        raise FrameError(frame_token, f"LiDAR file has no field(s) {missing} (fields: {list(fields)})", path, "lidar")
    order = ["x", "y", "z", *(f for f in fields if f not in ("x", "y", "z"))]
    try:
        points = np.asarray(pc.numpy(order), dtype=np.float64).reshape(-1, len(order))
    except Exception as exc:  # noqa: BLE001
        raise FrameError(frame_token, f"LiDAR file cannot be decoded: {type(exc).__name__}: {exc}", path, "lidar") from None
    return check_points(points, frame_token, path)


# -- frames ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class _FrameInfo:
    """A frame of the index: its key and where its dict is (the dict itself is read when it is labelled)."""

    key: FrameKey
    pickle_path: Path
    position: int  # in the pickle's list


_KEPT_FIELDS = (
    "lidar_path",
    "ego2global_translation",
    "ego2global_rotation",
    "traffic_lights",
    "map_location",
    "driving_command",
)


def _as_rotation(value: Any, what: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.shape == (4,):
        return quat_wxyz_to_rotation(a)
    if a.shape == (3, 3):
        return a
    raise GeometryError(f"{what} must be a (w, x, y, z) quaternion or a 3x3 matrix, got shape {a.shape}")


def _se3(rotation: Any, translation: Any, what: str) -> SE3:
    if rotation is None or translation is None:
        raise GeometryError(f"{what} is missing")
    t = np.asarray(translation, dtype=np.float64).reshape(-1)
    if t.shape != (3,):
        raise GeometryError(f"{what} translation must be 3 numbers, got {np.asarray(translation).tolist()}")
    return SE3(_as_rotation(rotation, what), t)


def _int_like(value: Any) -> bool:
    if isinstance(value, (bool, np.bool_)):
        return False
    if isinstance(value, (int, np.integer)):
        return True
    return isinstance(value, str) and value.strip().lstrip("-").isdigit()


def _is_identity(t: Any, q: Any) -> bool:
    try:
        tt = np.asarray(t, dtype=np.float64).reshape(-1)
        r = _as_rotation(q, "lidar2ego")
    except (GeometryError, TypeError, ValueError):
        return False
    return tt.shape == (3,) and bool(np.abs(tt).max() < 1e-6) and bool(np.abs(r - np.eye(3)).max() < 1e-6)


def _fmt(value: Any) -> str:
    try:
        return str(np.round(np.asarray(value, dtype=np.float64).reshape(-1), 4).tolist())
    except (TypeError, ValueError):
        return repr(value)[:80]


_WARNED_LIDAR2EGO: set[tuple[str, str]] = set()


def _warn(message: str) -> None:
    # a spawned worker builds its own adapter: the parent process has warned already
    import multiprocessing
    import sys

    if multiprocessing.parent_process() is None:
        print(f"warning: {message}", file=sys.stderr)


class NavsimAdapter:
    name = "navsim"

    def __init__(
        self,
        dataroot: str | Path,
        version: str | None = None,
        cameras: Sequence[str] = DEFAULT_CAMERAS,
        logs: Sequence[str] | None = None,
        tokens: str | Path | Sequence[str] | None = None,
        scenes: Sequence[str] | None = None,
        image_size_px: tuple[int, int] = IMAGE_SIZE_PX,
        index_cache: str | Path | bool | None = None,
        **_: object,
    ) -> None:
        self.dataroot = Path(dataroot).expanduser().resolve()
        if not self.dataroot.is_dir():
            raise DatasetError(f"NAVSIM dataroot does not exist: {self.dataroot}")
        logs_root = self.dataroot / LOGS_DIR
        if not logs_root.is_dir():
            raise DatasetError(
                f"not a NAVSIM dataroot: {logs_root} does not exist "
                f"(expected {LOGS_DIR}/<split>/<log>.pkl and {BLOBS_DIR}/<split>/<log>/ under {self.dataroot})"
            )
        self.split = self._find_split(logs_root, version)
        self.logs_dir = logs_root / self.split
        self.blobs_dir = self.dataroot / BLOBS_DIR / self.split
        if not self.blobs_dir.is_dir():
            raise DatasetError(
                f"not a NAVSIM dataroot: {self.blobs_dir} does not exist (the sensor blobs of split {self.split!r})"
            )
        self.cameras = tuple(cameras or DEFAULT_CAMERAS)
        unknown = [c for c in self.cameras if c not in NAVSIM_CAMERAS]
        if unknown:
            raise DatasetError(
                f"NAVSIM has no camera(s) {unknown}; its cameras are {list(NAVSIM_CAMERAS)} "
                "(e.g. --camera CAM_F0, or --pipeline pipelines/navsim.yaml)"
            )
        self.image_size_px = (int(image_size_px[0]), int(image_size_px[1]))
        if importlib.util.find_spec("pypcd4") is None:
            raise ConfigError(
                "the NAVSIM adapter reads MergedPointCloud .pcd files with pypcd4, which is not installed "
                "(pip install 'te-label[pointcloud]')"
            )
        if importlib.util.find_spec("cv2") is None:
            raise ConfigError(
                "the NAVSIM adapter undistorts nuPlan's camera images with OpenCV, which is not installed "
                "(pip install 'te-label[pointcloud]')"
            )

        self.lidar2ego_notes: list[str] = []
        token_set = set(read_token_file(tokens) if isinstance(tokens, (str, Path)) else tokens) if tokens else None
        entries = tuple(scenes) if scenes else ()
        paths = self._log_paths(logs, entries)

        # the index: only keys, read from the index cache where it is current (navsim_index)
        cache_dir = None if index_cache is False else (default_cache_dir() if index_cache in (None, True) else Path(index_cache))
        self.index_pickles_read = 0  # pickles unpickled to build the index (0 on a warm cache)
        indexes = []
        for path in paths:
            ix = index_log(path, self.dataroot, load_frame_pickle, _is_identity, cache_dir)
            self.index_pickles_read += not ix.from_cache
            indexes.append(ix)
        infos: list[_FrameInfo] = []
        for path, ix in zip(paths, indexes):
            for position, (token, timestamp_us, log_name, scene, scene_token) in enumerate(ix.frames):
                key = FrameKey(
                    dataset=self.name,
                    log=log_name,
                    scene=scene,
                    scene_token=scene_token,
                    frame_token=token,
                    timestamp_us=timestamp_us,
                )
                infos.append(_FrameInfo(key, path, position))
        self._frames = LogFrames(self.dataroot, load_frame_pickle, self._keep)
        seen: dict[str, Path] = {}
        for info in infos:
            other = seen.get(info.key.frame_token)
            if other is not None:
                # a frame's token is nuPlan's lidar_pc token (the lidar_pc table's primary key), one frame dict per
                # lidar_pc (OpenScene DriveEngine/process_data/create_openscene_metadata.py L86 and L130)
                raise duplicate_token(info.pickle_path, "frame token", info.key.frame_token, other, "remove one of the frames")
            seen[info.key.frame_token] = info.pickle_path

        if entries:
            entry_set = set(entries)
            matched: set[str] = set()
            kept = []
            for info in infos:
                k = info.key
                hit = {k.log, k.scene, k.scene_token, k.frame_token} & entry_set
                if hit:
                    matched |= hit
                    kept.append(info)
            unmatched = sorted(entry_set - matched)
            if unmatched:
                raise DatasetError(
                    f"{self.logs_dir}: no log, scene or frame {unmatched[:10]}"
                    + (f" ... ({len(unmatched)} in all)" if len(unmatched) > 10 else "")
                )
            infos = kept
        if token_set is not None:
            found = {i.key.frame_token for i in infos}
            missing = sorted(token_set - found)
            if missing:
                raise DatasetError(
                    f"{self.logs_dir}: {len(missing)} selected token(s) are not frames of the selection, e.g. {missing[:5]}"
                )
            infos = [i for i in infos if i.key.frame_token in token_set]
        infos.sort(key=lambda i: (i.key.log, i.key.timestamp_us, i.key.frame_token))
        self._infos = {i.key.frame_token: i for i in infos}
        self._keys = [i.key for i in infos]
        selected_pickles = {i.pickle_path for i in infos}
        for path, ix in zip(paths, indexes):
            if ix.lidar2ego is not None and path in selected_pickles:
                self._note_lidar2ego(ix.frames[0][2] if ix.frames else path.stem, ix.lidar2ego, path)

    # -- index ---------------------------------------------------------------------------

    @staticmethod
    def _find_split(logs_root: Path, version: str | None) -> str:
        if version:
            if "/" in version or "\\" in version or version in (".", ".."):
                raise DatasetError(f"NAVSIM split must be a folder name under {logs_root}, got {version!r}")
            if not (logs_root / version).is_dir():
                have = sorted(p.name for p in logs_root.iterdir() if p.is_dir())
                raise DatasetError(f"not a NAVSIM split: {logs_root / version} does not exist (splits: {have})")
            return version
        splits = sorted(p.name for p in logs_root.iterdir() if p.is_dir() and any(p.glob("*.pkl")))
        if not splits:
            raise DatasetError(f"not a NAVSIM dataroot: {logs_root} has no <split>/*.pkl")
        if len(splits) > 1:
            raise DatasetError(f"{logs_root} holds several splits {splits}; name one with --dataset-version")
        return splits[0]

    def _log_paths(self, logs: Sequence[str] | None, entries: Sequence[str]) -> list[Path]:
        available = {p.stem: p for p in sorted(self.logs_dir.glob("*.pkl"))}
        if not available:
            raise DatasetError(f"NAVSIM split {self.split}: {self.logs_dir} holds no .pkl")
        wanted = None
        if logs:
            bad = [l for l in logs if Path(l).name != l or l in (".", "..")]
            if bad:
                raise DatasetError(f"NAVSIM log names must be pickle stems in {self.logs_dir}, got {bad}")
            unknown = sorted(set(logs) - set(available))
            if unknown:
                raise DatasetError(f"{self.logs_dir}: no log(s) {unknown} (no such .pkl)")
            wanted = set(logs)
        if entries and all(e in available for e in entries):  # selection by log names only: read just those
            wanted = set(entries) if wanted is None else wanted & set(entries)
        names = sorted(available) if wanted is None else sorted(wanted)
        return [available[n] for n in names]

    def _note_lidar2ego(self, log_name: str, lidar2ego: tuple[Any, Any], path: Path) -> None:
        """One note (and one warning per process) per log whose lidar2ego is not the identity."""
        t, q = lidar2ego
        values = f"translation {_fmt(t)}, rotation (w, x, y, z) {_fmt(q)}"
        note = (
            f"NAVSIM log {log_name} ({path.name}): lidar2ego is not the identity ({values}); it is ignored, as "
            "NAVSIM and OpenScene ignore it: MergedPointCloud is in the ego frame and cams[*].sensor2lidar_* "
            "is the camera -> ego extrinsic"
        )
        self.lidar2ego_notes.append(note)
        if (str(self.dataroot), log_name) not in _WARNED_LIDAR2EGO:
            _WARNED_LIDAR2EGO.add((str(self.dataroot), log_name))
            _warn(note)

    def _keep(self, f: Mapping[str, Any]) -> dict:
        """The fields of a frame dict the adapter uses (the rest, e.g. ``anns``, is dropped at once)."""
        raw = {k: f.get(k) for k in _KEPT_FIELDS}
        raw["token"] = f.get("token")
        cams = f.get("cams") or {}
        raw["cams"] = {c: cams.get(c) for c in self.cameras} if isinstance(cams, Mapping) else cams
        return raw

    def frame_keys(self) -> list[FrameKey]:
        return list(self._keys)

    # -- frames --------------------------------------------------------------------------

    def _blob(self, relpath: Any, frame_token: str, what: str, pickle_path: Path) -> tuple[Path, str]:
        """Absolute path and dataroot-relative path of a sensor file named in a pickle."""
        if not isinstance(relpath, str) or not relpath:
            raise FrameError(frame_token, f"{what} path is missing in the frame dict", pickle_path, "load")
        norm = os.path.normpath(relpath)
        if os.path.isabs(relpath) or norm == ".." or norm.startswith(".." + os.sep):  # lexical: blobs may be symlinked
            raise FrameError(frame_token, f"{what} path {relpath!r} leaves {self.blobs_dir}", pickle_path, "load")
        return self.blobs_dir / norm, f"{BLOBS_DIR}/{self.split}/{norm}"

    def load_frame(self, key: FrameKey) -> Frame:
        info = self._infos.get(key.frame_token)
        if info is None:
            raise FrameError(key.frame_token, "not a frame of this NAVSIM selection", self.logs_dir, "load")
        token, src = key.frame_token, info.pickle_path
        try:
            raw = self._frames.frames_of(src)[info.position]
        except DatasetError as exc:  # the pickle cannot be read any more
            raise FrameError(token, str(exc), src, "load") from None
        except IndexError:
            raw = {}
        if str(raw.get("token")) != token:
            raise FrameError(token, "the pickle changed since it was indexed (rerun to re-index)", src, "load")
        if not isinstance(raw.get("cams"), Mapping):
            raise FrameError(token, "cams is not a mapping", src, "load")
        try:
            world_SE3_ego = _se3(raw["ego2global_rotation"], raw["ego2global_translation"], "ego2global")
        except GeometryError as exc:
            raise FrameError(token, str(exc), src, "load") from None
        views = []
        width_px, height_px = self.image_size_px
        for name in self.cameras:
            cam = raw["cams"].get(name)
            if not isinstance(cam, Mapping):
                raise FrameError(token, f"no {name} in the frame's cams", src, "load")
            try:
                # sensor2lidar_* is camera -> ego (see the module docstring): used as it is, as NAVSIM does
                ego_SE3_cam = SE3(
                    np.asarray(cam.get("sensor2lidar_rotation"), dtype=np.float64),
                    np.asarray(cam.get("sensor2lidar_translation"), dtype=np.float64),
                )
                distortion = cam.get("distortion")
                camera = PinholeCamera.from_K(
                    name,
                    np.asarray(cam.get("cam_intrinsic"), dtype=np.float64),
                    width_px,
                    height_px,
                    ego_SE3_cam,
                    None if distortion is None else np.asarray(distortion, dtype=np.float64),
                )
            except (GeometryError, TypeError, ValueError) as exc:
                raise FrameError(
                    token, f"{name} calibration (sensor2lidar_*, cam_intrinsic, distortion): {exc}", src, "load"
                ) from None
            path, relpath = self._blob(cam.get("data_path"), token, f"{name} image", src)
            views.append(
                CameraView(
                    camera=camera,
                    image_path=path,
                    image_relpath=relpath,
                    timestamp_us=key.timestamp_us,
                    world_SE3_ego=world_SE3_ego,
                )
            )
        lidar = None
        if raw.get("lidar_path"):
            path, relpath = self._blob(raw["lidar_path"], token, "LiDAR", src)
            lidar = LidarSweep(
                name=LIDAR_NAME,
                path=path,
                relpath=relpath,
                timestamp_us=key.timestamp_us,
                ego_SE3_lidar=SE3.identity(),
                world_SE3_ego=world_SE3_ego,
                load=functools.partial(load_merged_pcd, path, token),
            )
        lights = raw.get("traffic_lights")
        lights = [] if lights is None else lights
        try:
            pairs = list(lights)
            ok = all(len(p) == 2 and _int_like(p[0]) for p in pairs)
        except TypeError:
            ok = False
        if not ok:
            raise FrameError(
                token, f"traffic_lights must be a list of (lane_connector_id, is_red), got {lights!r}"[:300], src, "load"
            )
        metadata = {
            META_TRAFFIC_LIGHTS: lights,
            META_LOG_NAME: key.log,
            META_MAP_LOCATION: raw.get("map_location"),
            META_DRIVING_COMMAND: raw.get("driving_command"),
            META_PICKLE: str(src),
        }
        return Frame(key=key, cameras=tuple(views), lidar=lidar, metadata=metadata)


# -- the navsim component table ----------------------------------------------------------------


@dataclass(frozen=True)
class NavsimTrafficLight:
    lane_connector_id: int  # nuPlan map lane connector id, as in the pickle
    is_red: bool


@dataclass(frozen=True)
class NavsimFrameMeta:
    """A row of ``OUT/navsim/<shard_id>.parquet``: NAVSIM facts of a frame, as the pickle has them."""

    frame_token: str
    log_name: str
    map_location: Optional[str]
    driving_command: Optional[tuple[int, ...]]  # NAVSIM's one-hot (left, straight, right, unknown)
    traffic_lights: tuple[NavsimTrafficLight, ...]


class NavsimMetaComponent:
    """Stage ``navsim-meta``: writes ``traffic_lights`` (and log/map/command) per loaded frame."""

    name = "navsim"
    record_type = NavsimFrameMeta
    schema_version = "1"

    def __init__(self, **_: object) -> None:
        pass

    def compute(self, frame: Optional[Frame], record: Any) -> Optional[NavsimFrameMeta]:
        if frame is None:  # the frame could not be loaded: its error row says why
            return None
        if META_TRAFFIC_LIGHTS not in frame.metadata:
            raise ConfigError(
                f"stage navsim-meta needs frames of the navsim dataset (Frame.metadata['traffic_lights']); "
                f"frame {frame.key.frame_token} of dataset {frame.key.dataset} has none"
            )
        md = frame.metadata
        command = md.get(META_DRIVING_COMMAND)
        command_t = None if command is None else tuple(int(x) for x in np.asarray(command).reshape(-1))
        location = md.get(META_MAP_LOCATION)
        return NavsimFrameMeta(
            frame_token=frame.key.frame_token,
            log_name=str(md.get(META_LOG_NAME) or frame.key.log),
            map_location=None if location is None else str(location),
            driving_command=command_t,
            traffic_lights=tuple(NavsimTrafficLight(int(lc), bool(red)) for lc, red in md[META_TRAFFIC_LIGHTS]),
        )
