"""Bench2Drive HD maps (``maps/<Town>_HD_map.npz``): lane centerlines, their successors and the
traffic-light trigger volumes, read without running code, kept as compact arrays.

The file (Bench2Drive ``tools/gen_hdmap.py`` at release 0.0.4, commit 7ec25d1: L364-365
``arr = np.array(list(lane_marking_dict.items()), dtype=object)`` then
``np.savez_compressed(..., arr=arr)``; layout in the docstring of ``LankMarkingGettor``, L146-162)
is one object array ``arr`` of shape (N, 2): rows ``(road_id, road)`` where ``road`` maps

- a lane id (int) to a list of segments; a centerline segment has ``Type == 'Center'``,
  ``Points``: a list of ``((x, y, z), (roll, pitch, yaw), is_junction)`` every 0.05 m
  (``precision=0.05`` of ``get_lanemarkings``, L167; the centre point appended in
  ``get_lane_markings_two_side``) in driving order, ``Topology``: the ``(road_id, lane_id)`` of the
  lanes that follow (``get_connected_road_id``, L303: the driving lanes of ``waypoint.next(0.05)``),
  ``TopologyType``, ``Left``/``Right``: the neighbour lanes' ``(road_id, lane_id)``. Other segments (lane markings: ``Type`` 'Broken', 'Solid', ...) are
  ignored here.
- ``'Trigger_Volumes'`` to a list of ``{'Points': [[x, y, z], ...], 'Type': 'TrafficLight' |
  'StopSign', 'ParentActor_Location': [x, y, z]}``. For a light (``get_traffic_light_trigger_volume``, L89-138)
  the points are, for each lane its trigger volume covers, two points 0.4 lane widths either side
  of the lane's last waypoint before the junction (its stop line), then the same 0.5 m earlier
  (in reverse order).

All coordinates are CARLA world (left-handed: x forward, y right, z up); they are mirrored in y
here (the internal world of ``te_label.io.datasets.bench2drive``).

Safety: ``np.load(..., allow_pickle=True)`` would unpickle the array with no restriction (a
pickle can run any code). The ``.npy`` member is read here with numpy's format reader and its
pickle body with an unpickler that resolves only the numpy globals an object array needs; any
other global is refused with a ``DatasetError`` naming the file (the rule of the NAVSIM pickles
in ``te_label.io.datasets.navsim``).

Compact form (``TownMap``): each centerline segment is resampled to every ``MAP_STEP_M`` (0.5 m,
every 10th recorded point and the last) and stored in one float64 (P, 3) array with per-point
junction flags, CSR offsets per segment, successor lists and a k-d tree (scipy) over the points;
the Python objects of the file are dropped once converted. A town is loaded once per process
(``load_town_map`` caches by path, size and mtime).

Lane ids: ``"<road_id>:<lane_id>"``; where the file holds several centerline segments under one
(road, lane) key (a road walked from more than one lane section) the k-th is ``"<road>:<lane>:<k>"``.
A segment's successors are the segments of its ``Topology`` keys whose first point lies within
``SUCCESSOR_TOLERANCE_M`` of its last point (else the nearest such segment).

Per frame (``TownMap.frame_graph``): the segments with a point within ``range_m`` of the ego,
cut to their in-range run of points, in the ego frame; LCLC among them from the successors; the
ego lane: the segment of the anno's ego ``road_id``/``lane_id`` nearest the ego; LCTE: each
light's stop-line lanes (``stop_lanes``).

Stop-line lanes of a light (``stop_lanes``): as Bench2Drive's ``tools/data_collect.py``
(``get_actor_filter_traffic_light``, L944-958 at commit 7ec25d1: from the waypoint of the trigger
volume's world location, step forward 0.5 m while the next waypoint is not in a junction), each seed point is snapped to
the nearest non-junction centerline point (within ``SNAP_RADIUS_M``, ``|dz| <= SNAP_DZ_M``) and
walked forward along its segment and, past its end, into a non-junction successor, until the next
point lies in a junction: the segment holding that last point is the lane ending at the stop line.
Seeds: the anno's ``trigger_volume_location`` and, when a ``TrafficLight`` trigger volume of the
map has a point within ``TV_MATCH_M`` of the stop point so found, every point of that trigger
volume (one pair per lane of the approach), so a light governing a two-lane approach links both.
"""

from __future__ import annotations

import functools
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

import numpy as np

from te_label.foundation.errors import DatasetError
from te_label.io.datasets.safe_pickle import RestrictedUnpickler

MAP_STEP_M = 0.5
RECORDED_STEP_M = 0.05  # gen_hdmap.py get_lanemarkings(precision=0.05)
SUCCESSOR_TOLERANCE_M = 1.0
SNAP_RADIUS_M = 4.0
SNAP_DZ_M = 3.0
TV_MATCH_M = 2.5
MAX_WALK_SEGMENTS = 32
DEFAULT_RANGE_M = 50.0

_ALLOWED_GLOBALS = frozenset(
    {
        "numpy.core.multiarray._reconstruct",
        "numpy._core.multiarray._reconstruct",
        "numpy.core.multiarray.scalar",
        "numpy._core.multiarray.scalar",
        "numpy.ndarray",
        "numpy.dtype",
    }
)


def read_map_array(path: str | Path) -> np.ndarray:
    """The ``arr`` object array of a Bench2Drive HD map ``.npz``, unpickled with the restricted
    unpickler (see the module docstring); DatasetError naming the file when it is not one."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            if "arr.npy" not in names:
                raise DatasetError(f"Bench2Drive HD map {path}: no 'arr' array (members {names})")
            with zf.open("arr.npy") as fh:  # streamed: a large town's pickle is not held twice
                try:
                    version = np.lib.format.read_magic(fh)
                    if version == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                    elif version == (2, 0):
                        shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
                    else:
                        raise ValueError(f".npy format version {version} (gen_hdmap.py's np.savez_compressed writes 1.0)")
                except ValueError as exc:
                    raise DatasetError(f"Bench2Drive HD map {path}: 'arr' is not a .npy array: {exc}") from None
                if dtype != np.dtype(object):
                    raise DatasetError(
                        f"Bench2Drive HD map {path}: 'arr' has dtype {dtype}, expected an object array of (road_id, road) pairs"
                    )
                try:
                    value = RestrictedUnpickler(
                        fh,
                        path,
                        _ALLOWED_GLOBALS,
                        "Bench2Drive HD map",
                        "the map holds only builtins and numpy arrays; a file that needs more may execute code",
                    ).load()
                except DatasetError:
                    raise
                except Exception as exc:  # noqa: BLE001 - truncated/garbled pickles raise many kinds
                    raise DatasetError(f"Bench2Drive HD map {path} cannot be unpickled: {type(exc).__name__}: {exc}") from None
    except DatasetError:
        raise
    except FileNotFoundError:
        raise DatasetError(f"Bench2Drive HD map {path} does not exist") from None
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise DatasetError(f"Bench2Drive HD map {path} cannot be read: {exc}") from None
    arr = np.asarray(value, dtype=object)
    if arr.ndim != 2 or arr.shape[1] != 2 or tuple(arr.shape) != tuple(shape):
        raise DatasetError(f"Bench2Drive HD map {path}: 'arr' has shape {arr.shape}, expected (N, 2) rows of (road_id, road)")
    return arr


def _xyz_lh_to_internal(p: Sequence[float]) -> tuple[float, float, float]:
    return float(p[0]), -float(p[1]), float(p[2])


@dataclass(frozen=True, eq=False)
class TownMap:
    """A town's centerlines and light trigger volumes as compact arrays (see the module docstring)."""

    path: Path
    points: np.ndarray  # (P, 3) internal world, every MAP_STEP_M along each segment
    junction: np.ndarray  # (P,) bool
    seg_offsets: np.ndarray  # (S + 1,) points of segment s: [seg_offsets[s], seg_offsets[s + 1])
    seg_road: np.ndarray  # (S,)
    seg_lane: np.ndarray  # (S,)
    seg_ids: tuple[str, ...]
    succ_offsets: np.ndarray  # (S + 1,) CSR into succ_index
    succ_index: np.ndarray
    point_seg: np.ndarray  # (P,) segment of each point
    tv_offsets: np.ndarray  # (T + 1,) CSR into tv_points
    tv_points: np.ndarray  # (Q, 3) internal world
    tv_is_light: np.ndarray  # (T,) bool: Type == 'TrafficLight'

    @functools.cached_property
    def _tree(self):
        from scipy.spatial import cKDTree

        return cKDTree(self.points[:, :2])

    @functools.cached_property
    def _free_index(self) -> np.ndarray:
        return np.flatnonzero(~self.junction)

    @functools.cached_property
    def _free_tree(self):
        from scipy.spatial import cKDTree

        return cKDTree(self.points[self._free_index, :2]) if self._free_index.size else None

    @functools.cached_property
    def _tv_tree(self):
        from scipy.spatial import cKDTree

        return cKDTree(self.tv_points[:, :2]) if len(self.tv_points) else None

    @functools.cached_property
    def _tv_of_point(self) -> np.ndarray:
        return np.repeat(np.arange(len(self.tv_is_light), dtype=np.int64), np.diff(self.tv_offsets))

    @functools.cached_property
    def _stop_cache(self) -> dict:
        return {}

    @functools.cached_property
    def _by_key(self) -> dict[tuple[int, int], list[int]]:
        out: dict[tuple[int, int], list[int]] = {}
        for s, (r, l) in enumerate(zip(self.seg_road.tolist(), self.seg_lane.tolist())):
            out.setdefault((r, l), []).append(s)
        return out

    @property
    def num_segments(self) -> int:
        return len(self.seg_ids)

    def segment_points(self, s: int) -> np.ndarray:
        return self.points[self.seg_offsets[s] : self.seg_offsets[s + 1]]

    def successors(self, s: int) -> np.ndarray:
        return self.succ_index[self.succ_offsets[s] : self.succ_offsets[s + 1]]

    def segments_of(self, road_id: int, lane_id: int) -> list[int]:
        return list(self._by_key.get((int(road_id), int(lane_id)), ()))

    def end_direction(self, s: int) -> np.ndarray:
        """Unit bird's-eye driving direction (internal world) over the last metres of segment ``s``."""
        pts = self.segment_points(s)[:, :2]
        k = max(0, len(pts) - 1 - int(round(3.0 / MAP_STEP_M)))
        d = pts[-1] - pts[k]
        n = float(np.linalg.norm(d))
        return d / n if n > 1e-9 else np.array([1.0, 0.0])

    # -- stop lines -----------------------------------------------------------------------
    def _snap_free(self, point: np.ndarray) -> Optional[int]:
        if self._free_tree is None:
            return None
        k = min(8, self._free_index.size)
        dist, idx = self._free_tree.query(point[:2], k=k, distance_upper_bound=SNAP_RADIUS_M)
        for d, i in zip(np.atleast_1d(dist), np.atleast_1d(idx)):
            if not np.isfinite(d):
                break
            p = int(self._free_index[i])
            if abs(self.points[p, 2] - point[2]) <= SNAP_DZ_M:
                return p
        return None

    def _walk_to_stop(self, p: int) -> tuple[int, int]:
        """(segment, point) of the last non-junction point reached from point ``p`` going forward."""
        s = int(self.point_seg[p])
        for _ in range(MAX_WALK_SEGMENTS):
            end = int(self.seg_offsets[s + 1])
            j = p
            while j + 1 < end and not self.junction[j + 1]:
                j += 1
            if j + 1 < end:  # the next point is in a junction: j is the stop point
                return s, j
            nxt = [int(t) for t in self.successors(s) if not self.junction[self.seg_offsets[t]]]
            if not nxt:
                return s, j  # the segment ends where every successor is a junction lane
            s = nxt[0]
            p = int(self.seg_offsets[s])
        return s, p

    def stop_lanes(self, seed_world: np.ndarray) -> tuple[list[int], Optional[np.ndarray]]:
        """The segments ending at the stop line of a light whose trigger volume is at
        ``seed_world`` (internal world) and the lane direction there (unit, bird's-eye), or ([], None)."""
        seed = np.asarray(seed_world, dtype=np.float64).reshape(3)
        key = tuple(np.round(seed, 2).tolist())  # lights are static: every frame asks the same seeds
        hit = self._stop_cache.get(key)
        if hit is not None:
            return list(hit[0]), hit[1]
        p = self._snap_free(seed)
        if p is None:
            self._stop_cache[key] = ((), None)
            return [], None
        s0, stop = self._walk_to_stop(p)
        segs = [s0]
        if self._tv_tree is not None:
            near = self._tv_tree.query_ball_point(self.points[stop, :2], r=TV_MATCH_M)
            for t in sorted({int(self._tv_of_point[i]) for i in near}):
                if not self.tv_is_light[t]:
                    continue
                for q in self.tv_points[self.tv_offsets[t] : self.tv_offsets[t + 1]]:
                    pq = self._snap_free(q)
                    if pq is not None:
                        s, _ = self._walk_to_stop(pq)
                        if s not in segs:
                            segs.append(s)
        direction = self.end_direction(s0)
        self._stop_cache[key] = (tuple(segs), direction)
        return segs, direction

    # -- per frame ------------------------------------------------------------------------
    def frame_graph(
        self,
        ego_SE3_world: Any,
        ego_xyz_world: np.ndarray,
        ego_road_lane: Optional[tuple[int, int]],
        lights: Iterable[tuple[Sequence[str], Optional[np.ndarray]]],
        range_m: float = DEFAULT_RANGE_M,
    ) -> "MapFrameGraph":
        """The frame's lanes (ego frame), LCLC, ego lane and LCTE (see the module docstring).

        ``lights``: (te ids, trigger volume location in the internal world or None) per light actor."""
        idx = np.asarray(
            self._tree.query_ball_point(np.asarray(ego_xyz_world[:2], dtype=np.float64), r=float(range_m)), dtype=np.int64
        )
        lanes = []
        in_frame: dict[int, str] = {}
        if idx.size:
            idx.sort()
            segs = self.point_seg[idx]
            for s in np.unique(segs).tolist():
                sel = idx[segs == s]
                lo, hi = int(sel.min()), int(sel.max())
                if hi <= lo:
                    continue
                pts_world = self.points[lo : hi + 1]
                pts_ego = ego_SE3_world.transform_points(pts_world)
                junction_share = float(np.mean(self.junction[lo : hi + 1]))
                lanes.append((self.seg_ids[s], pts_ego, junction_share >= 0.5))
                in_frame[s] = self.seg_ids[s]
        lclc = []
        for s, sid in in_frame.items():
            for t in self.successors(s).tolist():
                if t in in_frame and t != s:
                    lclc.append((sid, in_frame[t]))
        ego_lane = None
        if ego_road_lane is not None:
            best = None
            for s in self.segments_of(*ego_road_lane):
                d = float(np.min(np.linalg.norm(self.segment_points(s)[:, :2] - np.asarray(ego_xyz_world[:2]), axis=1)))
                if best is None or d < best[0]:
                    best = (d, s)
            if best is not None and best[1] in in_frame:
                ego_lane = in_frame[best[1]]
        lcte = []
        for te_ids, seed in lights:
            if seed is None:
                continue
            segs, _ = self.stop_lanes(seed)
            for s in segs:
                if s in in_frame:
                    lcte.extend((in_frame[s], te_id) for te_id in te_ids)
        return MapFrameGraph(tuple(lanes), tuple(lclc), ego_lane, tuple(lcte), str(self.path))


@dataclass(frozen=True)
class MapFrameGraph:
    """A frame's lane graph from the HD map: lanes ``(lane_id, (n, 3) ego-frame points, is_junction)``,
    LCLC ``(from, to)``, the ego lane id (or None) and LCTE ``(lane_id, te_id)``."""

    lanes: tuple[tuple[str, np.ndarray, bool], ...]
    lclc: tuple[tuple[str, str], ...]
    ego_lane_id: Optional[str]
    lcte: tuple[tuple[str, str], ...]
    map_path: str


def _segment_points(seg: Any, where: str, path: Path) -> tuple[np.ndarray, np.ndarray]:
    raw = seg.get("Points")
    if not isinstance(raw, (list, tuple)) or len(raw) < 2:
        raise DatasetError(f"Bench2Drive HD map {path}: {where} centerline has fewer than 2 points")
    step = max(1, int(round(MAP_STEP_M / RECORDED_STEP_M)))
    keep = sorted(
        set(range(0, len(raw), step)) | {len(raw) - 1}
    )  # resampled before conversion: a large town has tens of millions of points
    try:
        xyz = np.array([_xyz_lh_to_internal(raw[k][0]) for k in keep], dtype=np.float64)
        junction = np.array([bool(raw[k][2]) for k in keep], dtype=bool)
    except (TypeError, ValueError, IndexError) as exc:
        raise DatasetError(
            f"Bench2Drive HD map {path}: {where} centerline point is not ((x, y, z), (roll, pitch, yaw), is_junction): {exc}"
        ) from None
    if not np.all(np.isfinite(xyz)):
        raise DatasetError(f"Bench2Drive HD map {path}: {where} centerline has non-finite points")
    return xyz, junction


def build_town_map(arr: np.ndarray, path: Path) -> TownMap:
    """The compact form of a map's ``arr`` (see the module docstring)."""
    centers: list[tuple[int, int, np.ndarray, np.ndarray, list]] = []
    tvs: list[tuple[np.ndarray, bool]] = []
    for row in arr:
        road_id, road = row[0], row[1]
        if not isinstance(road, dict):
            raise DatasetError(f"Bench2Drive HD map {path}: road {road_id!r} is not a dict of lanes")
        for lane_key, value in road.items():
            if lane_key == "Trigger_Volumes":
                for k, tv in enumerate(value or ()):
                    try:
                        pts = np.array([_xyz_lh_to_internal(p) for p in tv["Points"]], dtype=np.float64).reshape(-1, 3)
                    except (KeyError, TypeError, ValueError, IndexError) as exc:
                        raise DatasetError(
                            f"Bench2Drive HD map {path}: road {road_id} trigger volume {k} is malformed: {exc}"
                        ) from None
                    tvs.append((pts, str(tv.get("Type")) == "TrafficLight"))
                continue
            if not isinstance(value, (list, tuple)):
                raise DatasetError(f"Bench2Drive HD map {path}: road {road_id} lane {lane_key!r} is not a list of segments")
            for seg in value:
                if not isinstance(seg, dict) or seg.get("Type") != "Center":
                    continue
                where = f"road {road_id} lane {lane_key}"
                xyz, junction = _segment_points(seg, where, path)
                topo = []
                for t in seg.get("Topology") or ():
                    if isinstance(t, (list, tuple)) and len(t) == 2 and t[0] is not None and t[1] is not None:
                        topo.append((int(t[0]), int(t[1])))
                try:
                    centers.append((int(road_id), int(lane_key), xyz, junction, topo))
                except (TypeError, ValueError):
                    raise DatasetError(f"Bench2Drive HD map {path}: {where}: road and lane ids must be integers") from None
    if not centers:
        raise DatasetError(f"Bench2Drive HD map {path}: no 'Center' lane segments")
    counts: dict[tuple[int, int], int] = {}
    for r, l, *_ in centers:
        counts[(r, l)] = counts.get((r, l), 0) + 1
    seen: dict[tuple[int, int], int] = {}
    ids = []
    for r, l, *_ in centers:
        k = seen.get((r, l), 0)
        seen[(r, l)] = k + 1
        ids.append(f"{r}:{l}" if counts[(r, l)] == 1 else f"{r}:{l}:{k}")
    lengths = np.array([len(c[2]) for c in centers])
    seg_offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    points = np.concatenate([c[2] for c in centers])
    junction = np.concatenate([c[3] for c in centers])
    point_seg = np.repeat(np.arange(len(centers), dtype=np.int64), lengths)
    by_key: dict[tuple[int, int], list[int]] = {}
    for s, c in enumerate(centers):
        by_key.setdefault((c[0], c[1]), []).append(s)
    succ: list[list[int]] = []
    for s, c in enumerate(centers):
        last = c[2][-1, :2]
        out: list[int] = []
        for key in c[4]:
            cands = [t for t in by_key.get(key, ()) if t != s]
            if not cands:
                continue
            d = [float(np.linalg.norm(centers[t][2][0, :2] - last)) for t in cands]
            close = [t for t, dt in zip(cands, d) if dt <= SUCCESSOR_TOLERANCE_M]
            for t in close or [cands[int(np.argmin(d))]]:
                if t not in out:
                    out.append(t)
        succ.append(out)
    succ_offsets = np.concatenate([[0], np.cumsum([len(x) for x in succ])]).astype(np.int64)
    succ_index = np.array([t for x in succ for t in x], dtype=np.int64)
    tv_offsets = np.concatenate([[0], np.cumsum([len(p) for p, _ in tvs])]).astype(np.int64)
    tv_points = np.concatenate([p for p, _ in tvs]) if tvs else np.zeros((0, 3))
    return TownMap(
        path=path,
        points=points,
        junction=junction,
        seg_offsets=seg_offsets,
        seg_road=np.array([c[0] for c in centers], dtype=np.int64),
        seg_lane=np.array([c[1] for c in centers], dtype=np.int64),
        seg_ids=tuple(ids),
        succ_offsets=succ_offsets,
        succ_index=succ_index,
        point_seg=point_seg,
        tv_offsets=tv_offsets,
        tv_points=tv_points,
        tv_is_light=np.array([b for _, b in tvs], dtype=bool),
    )


@functools.lru_cache(maxsize=4)
def _load_cached(path: str, size: int, mtime_ns: int) -> TownMap:
    p = Path(path)
    return build_town_map(read_map_array(p), p)


def load_town_map(path: str | Path) -> TownMap:
    """A town's map, read once per process (cached by path, size and mtime); DatasetError naming the file."""
    p = Path(path).expanduser().resolve()
    try:
        st = p.stat()
    except FileNotFoundError:
        raise DatasetError(f"Bench2Drive HD map {p} does not exist") from None
    return _load_cached(str(p), st.st_size, st.st_mtime_ns)


def bev_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle between two bird's-eye vectors, degrees in [0, 180]."""
    na, nb = float(np.linalg.norm(a[:2])), float(np.linalg.norm(b[:2]))
    if na < 1e-9 or nb < 1e-9:
        return float("nan")
    c = float(np.dot(a[:2], b[:2])) / (na * nb)
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


__all__ = [
    "TownMap",
    "MapFrameGraph",
    "read_map_array",
    "build_town_map",
    "load_town_map",
    "bev_angle_deg",
    "MAP_STEP_M",
    "DEFAULT_RANGE_M",
]
