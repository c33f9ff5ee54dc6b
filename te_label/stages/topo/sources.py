"""Where a frame's lane graph comes from: OpenLane-V2 info files, Bench2Drive frame facts.

OpenLane-V2 (``annotation`` of a per-frame info JSON ``{split}/{segment_id}/info/{timestamp}.json``): ``lane_centerline``
(``id``, ``points`` (n, 3) in the ego frame, optional ``is_intersection_or_connector``),
``traffic_element`` (``id``, ``attribute``, ``category`` as the kind where present: an ``unknown`` of
category 2 is a road_sign, see ``te_label.io.datasets.openlanev2_files``), ``topology_lclc`` (M x M) and ``topology_lcte``
(M x N), rows and columns in list order. ``topology_lclc[i][j] = 1`` reads "lane i continues
into lane j" (row = predecessor); ``topology_lcte[i][k] = 1`` reads "TE k governs lane i". Values
of at least 0.5 count as edges (ground truth holds 0/1; predictions hold confidences). A frame
with lanes and TEs whose ``topology_lcte`` is missing or empty has no LCTE annotation (the
geometric association then describes it). Ids may be ints or strings; they are kept as strings.

Joining a frame to its info file: the OpenLane-V2 adapter passes the annotation in
``Frame.metadata`` (``openlanev2.annotation``, ``openlanev2.info_path``); for nuScenes frames
``OpenLaneV2Index`` finds the file by the CAM_FRONT timestamp and checks ``meta_data.source_id``
against the scene token (subset_B), like the OpenLane-V2 box source. Which files are frames and
what their annotation is (``<timestamp>-ls.json`` twins, Map-Element-Bucket-only roots, info
files without ``annotation``, which give a ``no_annotation`` row) is decided in
``te_label.io.datasets.openlanev2_files``. A centerline whose points share one (x, y) has no
direction: the frame's row is an error naming it.

Bench2Drive (``Frame.metadata`` set by its adapter): with the town's HD map
(``bench2drive.map_graph``, built by ``te_label.io.datasets.bench2drive_map``) the frame's
centerlines in the ego frame, LCLC from the map's ``Topology``, the ego lane of the anno's ego
road/lane ids and LCTE from each light's trigger volume to the lanes ending at its stop line (a
light with ``affects_ego`` that the map links to no lane is linked to the ego lane).
Without a map the per-frame annotations carry no lane geometry and no lane graph; the ego
vehicle's ``road_id``/``lane_id`` name its lane, and a light or sign whose ``affects_ego`` is true
governs it (upstream sets it for one light only, and not while the ego waits at it). That gives
the ego lane (by identity, no centerline) and annotated LCTE edges to it; successors are unknown
(``lane_graph_known`` False).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np

from te_label.foundation.errors import DatasetError, FrameError
from te_label.foundation.records.classes import UnknownClassError, te_class

# the Frame.metadata keys and the info reader live with the adapters that fill them (re-exported here)
from te_label.io.datasets.metadata import (  # noqa: F401
    META_B2D_EGO_LANE,
    META_B2D_MAP_GRAPH,
    META_B2D_TES,
    META_OLV2_ANNOTATION,
    META_OLV2_INFO_PATH,
)
from te_label.io.datasets.openlanev2_files import CategoryError, element_kind
from te_label.io.datasets.openlanev2_info import read_info  # noqa: E402,F401
from te_label.stages.topo.graph import Lane, LaneGraph, LCTEEdge, TEInfo
from te_label.stages.topo.records import EDGE_ANNOTATION

EDGE_THRESHOLD = 0.5


def _matrix(value: Any, rows: int, cols: int, what: str, token: str, path: object) -> Optional[np.ndarray]:
    """The matrix as an array, None when absent/empty (not annotated), FrameError when malformed."""
    if value is None:
        return None
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FrameError(token, f"OpenLane-V2 {what} is not a numeric matrix", path, "topo") from None
    if m.size == 0:
        if rows and cols:
            return None  # lanes and TEs but no matrix: not annotated
        return np.zeros((rows, cols))
    if m.shape != (rows, cols):
        raise FrameError(
            token, f"OpenLane-V2 {what} has shape {m.shape}, expected ({rows}, {cols}) from the lane and TE lists", path, "topo"
        )
    if not np.all(np.isfinite(m)):
        raise FrameError(token, f"OpenLane-V2 {what} holds non-finite values", path, "topo")
    return m


def graph_from_openlanev2(annotation: Mapping[str, Any], frame_token: str, path: object) -> tuple[LaneGraph, bool]:
    """The lane graph of an OpenLane-V2 ``annotation`` and whether LCTE was annotated."""
    if not isinstance(annotation, Mapping):
        raise FrameError(frame_token, "OpenLane-V2 annotation is not an object", path, "topo")
    raw_lanes = annotation.get("lane_centerline") or []
    raw_tes = annotation.get("traffic_element") or []
    lanes = []
    for i, lc in enumerate(raw_lanes):
        try:
            lane_id = str(lc["id"])
            lane = Lane(lane_id, np.asarray(lc["points"], dtype=np.float64), bool(lc.get("is_intersection_or_connector", False)))
        except (KeyError, TypeError, ValueError) as exc:
            raise FrameError(
                frame_token,
                f"lane_centerline {i} (id {lc.get('id') if isinstance(lc, dict) else None!r}) is malformed: {exc}",
                path,
                "topo",
            ) from None
        xy = lane.points_ego_m[:, :2]
        if not np.any(np.linalg.norm(np.diff(xy, axis=0), axis=1) > 0):
            # headings, the ego-lane test and the association all need a direction: the frame's row is an error naming the lane
            raise FrameError(
                frame_token,
                f"lane_centerline {i} (id {lane_id!r}) has zero length: all its points share one (x, y)",
                path,
                "topo",
            )
        lanes.append(lane)
    tes = []
    for k, te in enumerate(raw_tes):
        try:
            class_id = int(te["attribute"])
            te_class(class_id)
            kind = element_kind(te)
        except (KeyError, TypeError, ValueError, UnknownClassError, CategoryError) as exc:
            raise FrameError(frame_token, f"traffic_element {k} is malformed: {exc}", path, "topo") from None
        tes.append(TEInfo(str(te.get("id", k)), class_id, kind))
    try:
        graph_lanes = tuple(lanes)
        m, n = len(lanes), len(tes)
        lclc = _matrix(annotation.get("topology_lclc"), m, m, "topology_lclc", frame_token, path)
        lcte = _matrix(annotation.get("topology_lcte"), m, n, "topology_lcte", frame_token, path)
        lclc_edges = []
        if lclc is not None:
            for i, j in zip(*np.nonzero(lclc >= EDGE_THRESHOLD)):
                if i != j:
                    lclc_edges.append((lanes[i].lane_id, lanes[j].lane_id))
        lcte_edges = []
        if lcte is not None:
            for i, k in zip(*np.nonzero(lcte >= EDGE_THRESHOLD)):
                lcte_edges.append(LCTEEdge(lanes[i].lane_id, tes[k].te_id, EDGE_ANNOTATION, 1.0))
        graph = LaneGraph(graph_lanes, tuple(lclc_edges), tuple(tes), tuple(lcte_edges))
    except ValueError as exc:  # duplicate ids
        raise FrameError(frame_token, f"OpenLane-V2 annotation: {exc}", path, "topo") from None
    return graph, lcte is not None


def graph_from_bench2drive(metadata: Mapping[str, Any]) -> LaneGraph:
    """The lane graph of a Bench2Drive frame: from the HD map when the adapter found one, else
    the partial graph of the frame facts (see the module docstring)."""
    ego_lane = metadata.get(META_B2D_EGO_LANE)
    tes = metadata.get(META_B2D_TES) or ()
    infos = tuple(TEInfo(t.te_id, t.class_id) for t in tes if t.class_id is not None)
    mg = metadata.get(META_B2D_MAP_GRAPH)
    if mg is not None:
        known = {t.te_id for t in infos}
        lanes = tuple(Lane(lane_id, pts, bool(junction)) for lane_id, pts, junction in mg.lanes)
        edges = [LCTEEdge(lane_id, te_id, EDGE_ANNOTATION, 1.0) for lane_id, te_id in mg.lcte if te_id in known]
        linked = {e.te_id for e in edges}
        if mg.ego_lane_id is not None:  # a light upstream marks as affecting the ego that the map could not place
            edges += [
                LCTEEdge(mg.ego_lane_id, t.te_id, EDGE_ANNOTATION, 1.0)
                for t in tes
                if t.class_id is not None and t.affects_ego and t.te_id not in linked
            ]
        return LaneGraph(lanes, tuple(mg.lclc), infos, tuple(edges), lane_graph_known=True, ego_lane_hint=mg.ego_lane_id)
    edges = ()
    if ego_lane is not None:
        edges = tuple(
            LCTEEdge(str(ego_lane), t.te_id, EDGE_ANNOTATION, 1.0) for t in tes if t.class_id is not None and t.affects_ego
        )
    return LaneGraph((), (), infos, edges, lane_graph_known=False, ego_lane_hint=None if ego_lane is None else str(ego_lane))


class OpenLaneV2Index:
    """OpenLane-V2 info files by timestamp (``{split}/{segment}/info/{timestamp}.json``)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).expanduser().resolve()
        if not self.root.is_dir():
            raise DatasetError(f"OpenLane-V2 folder does not exist: {self.root}")
        from te_label.io.datasets.openlanev2_files import info_files

        self._by_ts: dict[int, list[Path]] = {}
        for f in info_files(self.root):  # <timestamp>-ls.json only where its <timestamp>.json is absent
            self._by_ts.setdefault(f.timestamp, []).append(f.path)
        if not self._by_ts:
            raise DatasetError(f"no OpenLane-V2 info files (<split>/<segment>/info/<timestamp>.json) under {self.root}")

    def find(self, timestamp: int, scene_token: str, frame_token: str) -> Optional[tuple[Path, dict]]:
        """The info file of a frame: its front-camera timestamp, checked against the scene token."""
        for path in sorted(self._by_ts.get(int(timestamp), [])):
            info = read_info(path, frame_token)
            source_id = str((info.get("meta_data") or {}).get("source_id", ""))
            if not source_id or source_id == scene_token:
                return path, info
        return None


__all__ = [
    "graph_from_openlanev2",
    "graph_from_bench2drive",
    "OpenLaneV2Index",
    "read_info",
    "META_OLV2_ANNOTATION",
    "META_OLV2_INFO_PATH",
    "META_B2D_TES",
    "META_B2D_EGO_LANE",
    "META_B2D_MAP_GRAPH",
]
