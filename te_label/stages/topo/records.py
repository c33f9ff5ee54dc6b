"""The topology component table: one row per frame, joined to the frames table on ``frame_token``.

Everything is keyed by the source's stable ids (lane ids and TE ids as strings), never by list
position: ``lclc`` is a list of directed lane -> lane edges, ``lcte`` a list of lane -> TE edges
(each with its ``source``: ``annotation`` or ``geometric``). OpenLane-V2 TE ids equal the lifted
elements' ``te_id`` in the frames table, so an edge's ``te_id`` finds its 3D element there.

Frames (see ``te_label.stages.topo.graph``): centerline points are metres in the ego frame (x forward,
y left, z up) at the front camera's time, as OpenLane-V2 gives them.

The embedding column is ``fixed_size_list<float32>[D]`` with ``D`` the encoder's dimension
(``embedding_dim``; 384 for the default all-MiniLM-L6-v2, the size of the checked-in schema
``schemas/topology.v1.json``); it is null when no encoder ran.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Optional

from te_label.foundation.records.arrow import Float32

Vec3 = tuple[float, float, float]

TOPO_SCHEMA_VERSION = "1"
DEFAULT_EMBEDDING_DIM = 384

TOPO_OK = "ok"
TOPO_NO_ANNOTATION = "no_annotation"  # no topology source for the frame (e.g. no OpenLane-V2 file)
TOPO_ERROR = "error"

EDGE_ANNOTATION = "annotation"
EDGE_GEOMETRIC = "geometric"


@dataclass(frozen=True)
class Centerline:
    lane_id: str
    points_ego_m: tuple[Vec3, ...]  # polyline in driving order, ego frame
    is_intersection_or_connector: bool


@dataclass(frozen=True)
class LaneLaneEdge:
    """LCLC: the end of ``from_lane_id`` continues into ``to_lane_id``."""

    from_lane_id: str
    to_lane_id: str


@dataclass(frozen=True)
class LaneTEEdge:
    """LCTE: TE ``te_id`` governs lane ``lane_id``."""

    lane_id: str
    te_id: str
    source: str  # annotation | geometric
    score: float  # 1.0 for annotations; the geometric rule's score in (0, 1]


@dataclass(frozen=True)
class ConnectedLane:
    """A centerline reached from the ego lane through LCLC."""

    lane_id: str
    hops: int  # 1: a direct successor of the ego lane
    direction: str  # straight | left | right
    heading_change_deg: float  # end heading minus the ego lane's end heading, (-180, 180], left positive


@dataclass(frozen=True)
class GoverningTE:
    """A TE that LCTE links to the ego lane or a connected centerline."""

    te_id: str
    class_id: int
    class_name: str
    kind: str  # traffic_light | road_sign
    lane_id: str  # the first lane of the subgraph it governs (ego lane first)
    edge_source: str  # annotation | geometric
    lifted: bool  # the frame's lifted elements hold this te_id


@dataclass(frozen=True)
class AssociationAgreement:
    """Geometric LCTE edges against the annotated ones, over lifted TEs and the frame's lanes."""

    true_positives: int
    false_positives: int
    false_negatives: int


@dataclass(frozen=True)
class TopologyRecord:
    dataset: str
    frame_token: str
    scene_token: str
    timestamp_us: int
    status: str  # ok | no_annotation | error
    error: Optional[str]
    source: str  # openlanev2 | bench2drive | none
    source_path: Optional[str]  # the file the topology was read from
    centerlines: tuple[Centerline, ...]
    lclc: tuple[LaneLaneEdge, ...]
    lcte: tuple[LaneTEEdge, ...]
    lane_graph_known: bool  # False: the source names the ego lane but gives no lane graph (Bench2Drive)
    ego_lane_id: Optional[str]
    ego_lane_distance_m: Optional[float]  # BEV distance from the ego origin to the ego lane
    connected: tuple[ConnectedLane, ...]
    governing: tuple[GoverningTE, ...]
    governing_te_ids: tuple[str, ...]
    governing_source: Optional[str]  # which LCTE the subgraph used: annotation | geometric
    association: Optional[AssociationAgreement]  # None unless both annotated and geometric edges could be compared
    sentence: Optional[str]
    encoder: Optional[str]
    embedding_dim: Optional[int]
    embedding: Optional[tuple[Float32, ...]] = None


@functools.cache
def topology_record_type(embedding_dim: int = DEFAULT_EMBEDDING_DIM) -> type:
    """``TopologyRecord`` with the embedding typed as fixed_size_list<float32>[embedding_dim].

    The rows themselves are ``TopologyRecord`` instances; this type only fixes the schema.
    """
    if embedding_dim < 1:
        raise ValueError(f"embedding_dim must be >= 1, got {embedding_dim}")
    fixed = tuple.__class_getitem__((Float32,) * embedding_dim)
    namespace = {
        "__annotations__": {"embedding": Optional[fixed]},
        "embedding": None,
        "__module__": __name__,
        "__doc__": f"TopologyRecord with a {embedding_dim}-d float32 embedding (schema only).",
    }
    return dataclass(frozen=True)(type(f"TopologyRecordD{embedding_dim}", (TopologyRecord,), namespace))


__all__ = [
    "Centerline",
    "LaneLaneEdge",
    "LaneTEEdge",
    "ConnectedLane",
    "GoverningTE",
    "AssociationAgreement",
    "TopologyRecord",
    "topology_record_type",
    "TOPO_SCHEMA_VERSION",
    "DEFAULT_EMBEDDING_DIM",
    "TOPO_OK",
    "TOPO_NO_ANNOTATION",
    "TOPO_ERROR",
    "EDGE_ANNOTATION",
    "EDGE_GEOMETRIC",
]
