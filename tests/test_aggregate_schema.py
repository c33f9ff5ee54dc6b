"""The aggregate table's schema is derived from its records; the checked-in copy must match."""

import json
from pathlib import Path

import pyarrow as pa

from te_label.foundation.records.arrow import from_row, schema_of, to_row
from te_label.io.shards.reader import read_shard_metadata
from te_label.io.shards.writer import write_records
from te_label.runs.aggregate.records import (
    AGGREGATE_SCHEMA,
    AGGREGATE_SCHEMA_FILE,
    AggregatedTE,
    AggregateFrame,
    aggregate_schema_json,
)

REPO = Path(__file__).resolve().parents[1]


def test_checked_in_aggregate_schema_matches_the_records():
    path = REPO / "schemas" / AGGREGATE_SCHEMA_FILE
    assert path.is_file(), f"{path} is missing"
    assert json.loads(path.read_text()) == aggregate_schema_json(), (
        "the aggregate records changed but schemas/ did not: run "
        "python -c \"from te_label.runs.aggregate.records import write_aggregate_schema as w; w('schemas')\" and review the diff"
    )


def test_schema_types_follow_the_records():
    te = AGGREGATE_SCHEMA.field("tes").type.value_type
    vec3 = pa.list_(pa.field("item", pa.float64(), nullable=False), 3)
    assert te.field("agg_center_ego_m").type == vec3 and not te.field("agg_center_ego_m").nullable
    assert te.field("agg_center_cam_m").nullable and te.field("track_id").nullable
    assert te.field("track_id").type == pa.int64() and not te.field("method").nullable
    assert AGGREGATE_SCHEMA.field("fallback").nullable and not AGGREGATE_SCHEMA.field("frame_token").nullable
    assert schema_of(AggregateFrame) == AGGREGATE_SCHEMA


def _frame():
    te = AggregatedTE(
        te_id="0",
        camera="CAM_FRONT",
        class_id=1,
        kind="traffic_light",
        track_id=3,
        method="lidar-fused",
        fallback=None,
        role="supporting",
        center_cam_m=(1.0, 2.0, 30.0),
        center_ego_m=(31.0, -1.0, 0.5),
        center_lidar_m=None,
        agg_center_cam_m=(1.0, 2.0, 30.1),
        agg_center_ego_m=(31.1, -1.0, 0.5),
        agg_center_lidar_m=(1.0, 31.0, -0.2),
        agg_center_world_m=(100.0, 200.0, 5.0),
        uncertainty_m=0.05,
        spread_m=0.02,
        residual_m=0.01,
        baseline_m=12.0,
        parallax_deg=3.0,
        num_observations=7,
        num_supporting=3,
        num_lidar_supporting=3,
        raw_state="red",
        smoothed_state="red",
        smoothed_class_id=1,
    )
    return AggregateFrame("f0", "nuscenes", "log", "scene-1", "st", 123, "ok", None, "adapter", 1, (te,))


def test_rows_roundtrip_through_the_writer(tmp_path):
    rec = _frame()
    assert from_row(AggregateFrame, to_row(rec)) == rec
    path = write_records(tmp_path / "a.parquet", [rec], AGGREGATE_SCHEMA, "abc", "nuscenes-00000-x", {"aggregate": {"k": 1}}, "1")
    import pyarrow.parquet as pq

    back = [from_row(AggregateFrame, r) for r in pq.read_table(path).to_pylist()]
    assert back == [rec]
    meta = read_shard_metadata(path)
    assert meta["config_hash"] == "abc" and meta["schema_version"] == "1" and json.loads(meta["aggregate"]) == {"k": 1}
    assert not list(tmp_path.glob(".*"))
