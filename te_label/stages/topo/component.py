"""The ``topo`` stage: a ``FrameComponent`` that writes one ``TopologyRecord`` per frame to the
``topology`` table (``OUT/topology/<shard_id>.parquet``, joined to the frames on ``frame_token``).

Per frame: find the lane graph (``sources``), extract the ego-centric subgraph (``graph``) with
the annotated LCTE when there is one, else with the geometric association of the lifted TEs
(``association``); describe it (``sentence``); embed the sentence (``encoder``, optional).
Geometric edges are computed for every frame with lanes and lifted TEs and stored beside the
annotated ones (``LaneTEEdge.source``), with their agreement when both exist.

Options (``TopoOptions``; the ``topo`` section of a run, or ``te-label topo``'s flags):
``openlanev2`` (folder joined to nuScenes frames), ``encoder`` (default all-MiniLM-L6-v2; none),
``max_depth`` (LCLC hops, default 1), ``straight_threshold_deg`` (30), ``lcte``
(``auto``: annotation when present else geometric; ``annotation``; ``geometric``), the
association parameters.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional

from te_label.foundation.errors import ConfigError, FrameError
from te_label.foundation.records import STATUS_ERROR, Frame, FrameRecord, te_class
from te_label.io.datasets.openlanev2_files import annotation_of
from te_label.stages.topo.association import AssociationParams, TEPosition, agreement, associate
from te_label.stages.topo.encoder import DEFAULT_ENCODER, DEFAULT_ENCODER_DIM, SentenceEncoder, is_default, is_none, open_encoder
from te_label.stages.topo.graph import STRAIGHT_THRESHOLD_DEG, LaneGraph, LCTEEdge, TEInfo, extract
from te_label.stages.topo.records import (
    EDGE_ANNOTATION,
    EDGE_GEOMETRIC,
    TOPO_ERROR,
    TOPO_NO_ANNOTATION,
    TOPO_OK,
    TOPO_SCHEMA_VERSION,
    AssociationAgreement,
    Centerline,
    ConnectedLane,
    GoverningTE,
    LaneLaneEdge,
    LaneTEEdge,
    TopologyRecord,
    topology_record_type,
)
from te_label.stages.topo.sentence import topology_sentence
from te_label.stages.topo.sources import (
    META_B2D_EGO_LANE,
    META_B2D_TES,
    META_OLV2_ANNOTATION,
    META_OLV2_INFO_PATH,
    OpenLaneV2Index,
    graph_from_bench2drive,
    graph_from_openlanev2,
)

LCTE_MODES = ("auto", "annotation", "geometric")
FRONT_CAMERA = "CAM_FRONT"


@dataclass(frozen=True)
class TopoOptions:
    openlanev2: Optional[str] = None
    encoder: Optional[str] = DEFAULT_ENCODER  # none: no embedding
    encoder_device: str = "cpu"
    encoder_batch: int = 32
    max_depth: int = 1
    straight_threshold_deg: float = STRAIGHT_THRESHOLD_DEG
    lcte: str = "auto"
    association: AssociationParams = field(default_factory=AssociationParams)
    camera: str = FRONT_CAMERA  # the camera whose timestamp joins nuScenes frames to OpenLane-V2

    def validate(self) -> "TopoOptions":
        if self.max_depth < 1:
            raise ConfigError(f"topo max_depth must be >= 1, got {self.max_depth}")
        if not 0.0 < self.straight_threshold_deg < 180.0:
            raise ConfigError(f"topo straight_threshold_deg must lie in (0, 180), got {self.straight_threshold_deg}")
        if self.lcte not in LCTE_MODES:
            raise ConfigError(f"topo lcte must be one of {LCTE_MODES}, got {self.lcte!r}")
        return self

    def hashed(self) -> dict:
        """What changes the rows (not where the OpenLane-V2 folder lives)."""
        d = dataclasses.asdict(self)
        d.pop("openlanev2")
        d.pop("encoder_batch")
        d.pop("encoder_device")
        return d


def options_from(values: Mapping[str, Any] | None) -> TopoOptions:
    values = dict(values or {})
    assoc = values.pop("association", None)
    names = {f.name for f in dataclasses.fields(TopoOptions)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ConfigError(f"topo: unknown option(s) {unknown}; known: {sorted(names)}")
    if isinstance(assoc, Mapping):
        anames = {f.name for f in dataclasses.fields(AssociationParams)}
        bad = sorted(set(assoc) - anames)
        if bad:
            raise ConfigError(f"topo.association: unknown option(s) {bad}; known: {sorted(anames)}")
        values["association"] = AssociationParams(**assoc)
    elif isinstance(assoc, AssociationParams):
        values["association"] = assoc
    return TopoOptions(**{k: v for k, v in values.items() if v is not None}).validate()


class TopologyComponent:
    """``FrameComponent`` for the ``topo`` stage (see the module docstring).

    The runner builds it with ``run_config`` (the run's ``RunConfig``), which supplies ``openlanev2``
    (nuScenes frames are joined to that folder) and the ``topo`` section's options. Built with no
    options it reads only the topology that the adapter passes in ``Frame.metadata`` (OpenLane-V2
    and Bench2Drive adapters) and embeds with the default encoder.
    """

    name = "topology"  # the table: OUT/topology/<shard_id>.parquet (pipeline.run_folder.TOPOLOGY_DIR)
    schema_version = TOPO_SCHEMA_VERSION
    schema_record_type = topology_record_type()  # the checked-in schema (default encoder's 384-d)

    def __init__(self, run_config: Any = None, options: TopoOptions | Mapping[str, Any] | None = None, **kwargs: Any) -> None:
        values: dict[str, Any] = {}
        if run_config is not None:
            section = getattr(run_config, "topo", None)
            if section is not None:
                values.update(dataclasses.asdict(section) if dataclasses.is_dataclass(section) else dict(section))
            if getattr(run_config, "openlanev2", None) and not values.get("openlanev2"):
                values["openlanev2"] = run_config.openlanev2
        if isinstance(options, TopoOptions):
            values.update(dataclasses.asdict(options))
        elif options:
            values.update(options)
        values.update({k: v for k, v in kwargs.items() if v is not None})
        self.options = options_from(values)
        self._index: Optional[OpenLaneV2Index] = OpenLaneV2Index(self.options.openlanev2) if self.options.openlanev2 else None
        self._encoder: Optional[SentenceEncoder] = None
        self._encoder_loaded = is_none(self.options.encoder)

    # -- encoder ---------------------------------------------------------------------------
    @property
    def encoder(self) -> Optional[SentenceEncoder]:
        if not self._encoder_loaded:
            self._encoder = open_encoder(self.options.encoder, self.options.encoder_device, self.options.encoder_batch)
            self._encoder_loaded = True
        return self._encoder

    @property
    def record_type(self) -> type:
        """The row type whose schema the writer uses: the embedding sized for this encoder.

        The default encoder's size is known without loading it (the writer's copy of the
        component, in the main process, then never loads the model)."""
        if not self._encoder_loaded and is_default(self.options.encoder):
            return topology_record_type(DEFAULT_ENCODER_DIM)
        enc = self.encoder
        return topology_record_type(enc.dim) if enc is not None else self.schema_record_type

    # -- per frame -------------------------------------------------------------------------
    def _graph_for(self, frame: Optional[Frame], record: FrameRecord) -> tuple[Optional[LaneGraph], bool, str, Optional[str]]:
        """(graph or None, LCTE annotated, source name, source path)."""
        token = record.frame_token
        meta = frame.metadata if frame is not None else {}
        if META_OLV2_ANNOTATION in meta:
            path = meta.get(META_OLV2_INFO_PATH)
            if meta[META_OLV2_ANNOTATION] is None:  # an info file without annotation (the test split)
                return None, False, "openlanev2", None if path is None else str(path)
            graph, annotated = graph_from_openlanev2(meta[META_OLV2_ANNOTATION], token, path)
            return graph, annotated, "openlanev2", None if path is None else str(path)
        if META_B2D_TES in meta or META_B2D_EGO_LANE in meta:
            return graph_from_bench2drive(meta), True, "bench2drive", meta.get("bench2drive.anno_path")
        if self._index is not None:
            ts = None
            for cam in record.cameras:
                if cam.camera == self.options.camera:
                    ts = cam.timestamp_us
            if ts is None and frame is not None:
                try:
                    ts = frame.camera(self.options.camera).timestamp_us
                except KeyError:
                    ts = None
            if ts is not None:
                found = self._index.find(ts, record.scene_token, token)
                if found is not None:
                    path, info = found
                    annotation = annotation_of(info, path)
                    if annotation is None:
                        return None, False, "openlanev2", str(path)
                    graph, annotated = graph_from_openlanev2(annotation, token, path)
                    return graph, annotated, "openlanev2", str(path)
        return None, False, "none", None

    def compute(self, frame: Optional[Frame], record: FrameRecord, encode: bool = True) -> TopologyRecord:
        """The frame's row: ``no_annotation`` without a topology source, ``error`` (naming the
        file) when the source is malformed; ``encode=False`` leaves the embedding to the caller."""
        try:
            graph, annotated, source, path = self._graph_for(frame, record)
        except FrameError as exc:
            return self._row(record, TOPO_ERROR, str(exc), "none", None)
        if graph is None:
            why = None
            if self._index is None and source == "none":  # not a missing file: nothing told the stage where topology lives
                why = (
                    f"frame {record.frame_token}: no topology source: dataset {record.dataset} frames carry none and the topo "
                    "stage has no OpenLane-V2 folder (run `te-label topo RUN --openlanev2 DIR`)"
                )
            return self._row(record, TOPO_NO_ANNOTATION, why, source, path)
        return self.describe(record, graph, annotated, source, path, encode=encode)

    def describe(
        self, record: FrameRecord, graph: LaneGraph, lcte_annotated: bool, source: str, path: Optional[str], encode: bool = True
    ) -> TopologyRecord:
        """The row of a frame whose lane graph is known; ``encode=False`` leaves the embedding to the caller."""
        opts = self.options
        lifted = {te.te_id: te for te in record.tes} if record.status != STATUS_ERROR else {}
        geometric: list[LCTEEdge] = []
        if graph.lanes and lifted:
            positions = [TEPosition(t.te_id, (t.center_ego_m[0], t.center_ego_m[1])) for t in record.tes]
            geometric = associate(graph.lanes, positions, opts.association)
        annotated_edges = list(graph.lcte)
        if opts.lcte == "geometric" or (opts.lcte == "auto" and not lcte_annotated):
            used, used_source = geometric, (EDGE_GEOMETRIC if graph.lanes else None)
        else:
            used, used_source = annotated_edges, EDGE_ANNOTATION
        # TEs known to the frame: the annotation's, plus lifted ones it does not list (detector boxes)
        known = {t.te_id for t in graph.tes}
        more = tuple(TEInfo(te_id, te.class_id, te.kind) for te_id, te in lifted.items() if te_id not in known)
        if more:
            graph = LaneGraph(graph.lanes, graph.lclc, graph.tes + more, graph.lcte, graph.lane_graph_known, graph.ego_lane_hint)
        sub = extract(graph, used, opts.max_depth, opts.straight_threshold_deg)
        sentence = topology_sentence(sub)
        assoc = None
        if lcte_annotated and graph.lanes and lifted:
            tp, fp, fn = agreement(geometric, annotated_edges, set(lifted))
            assoc = AssociationAgreement(tp, fp, fn)
        enc = self.encoder if encode else None
        vec = tuple(float(x) for x in enc.encode_one(sentence)) if enc is not None else None
        governing = tuple(
            GoverningTE(
                g.te_id,
                g.class_id,
                te_class(g.class_id).name,
                g.kind or te_class(g.class_id).kind,
                g.lane_id,
                g.edge_source,
                g.te_id in lifted,
            )
            for g in sub.governing
        )
        return TopologyRecord(
            dataset=record.dataset,
            frame_token=record.frame_token,
            scene_token=record.scene_token,
            timestamp_us=record.timestamp_us,
            status=TOPO_OK,
            error=None,
            source=source,
            source_path=path,
            centerlines=tuple(
                Centerline(
                    l.lane_id,
                    tuple((float(p[0]), float(p[1]), float(p[2])) for p in l.points_ego_m),
                    l.is_intersection_or_connector,
                )
                for l in graph.lanes
            ),
            lclc=tuple(LaneLaneEdge(a, b) for a, b in graph.lclc),
            lcte=tuple(LaneTEEdge(e.lane_id, e.te_id, e.source, float(e.score)) for e in annotated_edges + geometric),
            lane_graph_known=graph.lane_graph_known,
            ego_lane_id=sub.ego_lane_id,
            ego_lane_distance_m=sub.ego_lane_distance_m,
            connected=tuple(ConnectedLane(c.lane_id, c.hops, c.direction, float(c.heading_change_deg)) for c in sub.connected),
            governing=governing,
            governing_te_ids=tuple(g.te_id for g in governing),
            governing_source=used_source if sub.ego_lane_id else None,
            association=assoc,
            sentence=sentence,
            encoder=None if enc is None else enc.name,
            embedding_dim=None if vec is None else len(vec),
            embedding=vec,
        )

    def _row(self, record: FrameRecord, status: str, error: Optional[str], source: str, path: Optional[str]) -> TopologyRecord:
        return TopologyRecord(
            dataset=record.dataset,
            frame_token=record.frame_token,
            scene_token=record.scene_token,
            timestamp_us=record.timestamp_us,
            status=status,
            error=error,
            source=source,
            source_path=path,
            centerlines=(),
            lclc=(),
            lcte=(),
            lane_graph_known=False,
            ego_lane_id=None,
            ego_lane_distance_m=None,
            connected=(),
            governing=(),
            governing_te_ids=(),
            governing_source=None,
            association=None,
            sentence=None,
            encoder=None,
            embedding_dim=None,
            embedding=None,
        )


__all__ = ["TopologyComponent", "TopoOptions", "options_from", "LCTE_MODES"]
