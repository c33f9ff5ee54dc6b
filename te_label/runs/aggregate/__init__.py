"""Multi-frame aggregation: each static traffic element placed once per scene (NAVSIM: per log).

``aggregate_run(run_dir)`` reads a finished run folder's frames shards in order, puts every lifted
element in the world frame, associates the observations of one physical element across frames
(tracks), estimates one position per track (LiDAR-fused, triangulated from the moving camera, or
single-frame), smooths light states with an HMM, and writes ``RUN/aggregate/<shard>.parquet``:
per frame and element the track id, the single-frame and the aggregated centers, the uncertainty,
the method and the raw and smoothed states (``records.AggregateFrame``).

Modules: ``config`` (settings, noise model), ``calib`` (camera models for rays), ``estimate``
(positions), ``scene`` (association per scene), ``states`` (light-state HMM), ``run`` (streaming,
resume, writing), ``te_label.consumers.evaluation.aggregate`` evaluates against truth; tests/aggregate_synth.py makes a synthetic log.
"""

from te_label.runs.aggregate.config import AggregateConfig
from te_label.runs.aggregate.records import (
    AGGREGATE_DIR,
    AGGREGATE_SCHEMA,
    AGGREGATE_SCHEMA_VERSION,
    AggregatedTE,
    AggregateFrame,
    aggregate_schema_json,
)
from te_label.runs.aggregate.run import aggregate_run
from te_label.runs.aggregate.states import LightHMM

__all__ = [
    "aggregate_run",
    "AggregateConfig",
    "AggregateFrame",
    "AggregatedTE",
    "AGGREGATE_DIR",
    "AGGREGATE_SCHEMA",
    "AGGREGATE_SCHEMA_VERSION",
    "aggregate_schema_json",
    "LightHMM",
]
