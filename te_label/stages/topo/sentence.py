"""The method's topology sentence, filled from an ``EgoSubgraph``.

Planners encode this sentence with a frozen BERT-family encoder as an auxiliary input (encoding
the subgraph as language, with BERT-base or the as good and a little faster DistilBERT, beats a
graph network).

Template (the slots are the TE phrases, the count and the direction words):

    There are {TE phrases} ahead controlling the current ego-lane, which connects {N} {directions} centerline.

e.g. ``There are a green traffic_light, a green traffic_light ahead controlling the current ego-lane,
which connects 1 straight centerline.`` (Where the template is quoted with its slots typeset as
code, the backticks mark the slots and are not part of the sentence.)

- A TE phrase is ``a {class name} {kind}``: ``a red traffic_light``, ``a no_right_turn road_sign``
  (always ``a``, as in the template); the kind is the TE's own where its source gives one
  (OpenLane-V2 ``category``: ``a unknown road_sign``), else its class's; phrases are joined by ``", "`` in the frame's TE order.
- ``{N}`` is the number of connected centerlines; ``{directions}`` their distinct direction words
  in the order straight, left, right, joined as an English list: ``straight``,
  ``straight and left``, ``straight, left and right``. ``centerline`` stays singular (template
  text).

Defined wording for the cases the template does not cover:

- no governing TE: the head is ``There is no traffic element controlling the current ego-lane``;
- no connected centerline: the tail is ``, which connects no centerline.``;
- the source names the ego lane but has no lane graph (Bench2Drive): the sentence ends after
  ``ego-lane`` (``... controlling the current ego-lane.``), since "no centerline" would be false;
- no lane at all: ``There is no lane centerline around the ego vehicle.``
"""

from __future__ import annotations

from typing import Optional, Sequence

from te_label.foundation.records.classes import te_class
from te_label.stages.topo.graph import DIRECTION_ORDER, EgoSubgraph

HEAD_TES = "There are {tes} ahead controlling the current ego-lane"
HEAD_NO_TE = "There is no traffic element controlling the current ego-lane"
TAIL_CONNECTED = ", which connects {count} {directions} centerline."
TAIL_NO_CONNECTED = ", which connects no centerline."
TAIL_GRAPH_UNKNOWN = "."
NO_LANE = "There is no lane centerline around the ego vehicle."


def te_phrase(class_id: int, kind: Optional[str] = None) -> str:
    c = te_class(class_id)
    return f"a {c.name} {kind or c.kind}"


def english_list(words: Sequence[str]) -> str:
    if len(words) <= 1:
        return "".join(words)
    return ", ".join(words[:-1]) + " and " + words[-1]


def direction_phrase(directions: Sequence[str]) -> str:
    distinct = [d for d in DIRECTION_ORDER if d in set(directions)]
    return english_list(distinct)


def topology_sentence(sub: EgoSubgraph) -> str:
    if not sub.has_lanes or sub.ego_lane_id is None:
        return NO_LANE
    if sub.governing:
        head = HEAD_TES.format(tes=", ".join(te_phrase(g.class_id, g.kind) for g in sub.governing))
    else:
        head = HEAD_NO_TE
    if not sub.lane_graph_known:
        return head + TAIL_GRAPH_UNKNOWN
    if not sub.connected:
        return head + TAIL_NO_CONNECTED
    return head + TAIL_CONNECTED.format(
        count=len(sub.connected), directions=direction_phrase([c.direction for c in sub.connected])
    )


__all__ = [
    "topology_sentence",
    "te_phrase",
    "direction_phrase",
    "english_list",
    "NO_LANE",
    "HEAD_TES",
    "HEAD_NO_TE",
    "TAIL_CONNECTED",
    "TAIL_NO_CONNECTED",
    "TAIL_GRAPH_UNKNOWN",
]
