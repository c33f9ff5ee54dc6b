"""Extra per-frame tables ("components"), joined to the frames table on ``frame_token``.

Following the one-table-per-component layout, a stage that adds per-frame data beyond the
lifted elements (topology, dataset-specific fields) is a component: a frozen record type whose
Arrow schema is derived like the frames table, and a ``compute`` called once per labelled frame.
Its rows go to ``OUT/<name>/<shard_id>.parquet``, written before the frames shard, so the
frames shard stays the marker that a unit of work is complete.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any, Optional, Protocol

from te_label.foundation.errors import ConfigError

if TYPE_CHECKING:
    from te_label.foundation.records import Frame, FrameRecord


class FrameComponent(Protocol):
    name: str  # table (folder) name
    record_type: type  # frozen dataclass with a ``frame_token`` field
    schema_version: str

    def compute(self, frame: Optional["Frame"], record: "FrameRecord") -> Optional[Any]:
        """This component's row for a frame, or None to write no row for it."""


# stage name -> "module:Class" of its component; imported only when the stage is asked for.
COMPONENTS: dict[str, str] = {
    "navsim-meta": "te_label.io.datasets.navsim:NavsimMetaComponent",  # NAVSIM traffic_lights etc. -> OUT/navsim/
    "topo": "te_label.stages.topo.component:TopologyComponent",  # lane graph, ego-centric subgraph, sentence, embedding -> OUT/topology/
}


def open_component(stage: str, **options: Any) -> FrameComponent:
    try:
        target = COMPONENTS[stage]
    except KeyError:
        raise ConfigError(f"stage {stage!r} has no component; known: {sorted(COMPONENTS)}") from None
    module_name, cls_name = target.split(":")
    return getattr(importlib.import_module(module_name), cls_name)(**options)
