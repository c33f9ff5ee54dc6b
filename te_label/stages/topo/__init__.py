"""Topology: OpenLane-V2-style lane graphs, the method's ego-centric subgraph, its sentence and embedding.

Modules: ``records`` (the ``topology`` component table), ``graph`` (lanes, ego lane, connected
centerlines, direction words, extraction), ``sentence`` (the template and its defined wordings),
``association`` (geometric lane -> TE edges and their agreement with annotated ones),
``encoder`` (frozen sentence encoders), ``sources`` (OpenLane-V2 info files, Bench2Drive frame
facts), ``component`` (the ``topo`` stage), ``posthoc`` (``te-label topo`` over a run folder),
``summary`` (``inspect``).
"""

from te_label.stages.topo.graph import Lane, LaneGraph, LCTEEdge, TEInfo, extract
from te_label.stages.topo.records import TopologyRecord
from te_label.stages.topo.sentence import topology_sentence

__all__ = ["Lane", "LaneGraph", "LCTEEdge", "TEInfo", "extract", "topology_sentence", "TopologyRecord"]
