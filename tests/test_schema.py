"""The shard schema is derived from the records and the checked-in copy must match it."""

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from te_label import __version__
from te_label.foundation.records import Box2D, CameraRef, FrameRecord, TrafficElement3D
from te_label.foundation.records.arrow import from_row, schema_of, to_row
from te_label.io.shards import FRAME_SCHEMA, SCHEMA_VERSION, frame_schema_json, write_records
from te_label.io.shards.reader import read_frames, read_shard_metadata

REPO = Path(__file__).resolve().parents[1]


def test_checked_in_schema_matches_records():
    path = REPO / "schemas" / f"frames.v{SCHEMA_VERSION}.json"
    assert path.is_file(), "run `make schemas` and commit schemas/"
    assert json.loads(path.read_text()) == frame_schema_json(), (
        "the records changed but schemas/ did not: run `make schemas`, review the diff, "
        "and bump SCHEMA_VERSION if old shards can no longer be read"
    )


def test_schema_types_follow_the_records():
    te = FRAME_SCHEMA.field("tes").type.value_type
    assert te.field("center_ego_m").type == pa.list_(pa.field("item", pa.float64(), nullable=False), 3)
    assert te.field("center_lidar_m").nullable and not te.field("center_ego_m").nullable
    assert FRAME_SCHEMA.field("timestamp_us").type == pa.int64()
    assert FRAME_SCHEMA.field("error").nullable and not FRAME_SCHEMA.field("status").nullable


def _record(token="f0", n=2):
    tes = tuple(
        TrafficElement3D(
            te_id=str(i),
            camera="CAM_FRONT",
            class_id=1,
            class_name="red",
            kind="traffic_light",
            score=0.9,
            box=Box2D(10, 20, 30, 60),
            center_u_px=20,
            center_v_px=40,
            depth_m=25.0,
            depth_source="lidar",
            reference_depth_m=24.0,
            reference_source="size-prior",
            lidar_depth_m=25.1,
            num_lidar_points=4,
            num_support_points=3,
            center_cam_m=(1.0, 2.0, 25.0),
            center_lidar_m=None,
            center_ego_m=(26.0, -1.0, 0.5),
        )
        for i in range(n)
    )
    return FrameRecord(
        "nuscenes",
        "log",
        "scene-1",
        "st",
        token,
        123,
        "ok",
        None,
        (CameraRef("CAM_FRONT", "samples/x.jpg", 120),),
        "samples/l.bin",
        123,
        tuple(float(x) for x in range(16)),
        n,
        tes,
    )


def test_rows_roundtrip_through_parquet(tmp_path):
    recs = [_record("a", 2), _record("b", 0)]
    path = write_records(tmp_path / "s.parquet", recs, FRAME_SCHEMA, "abc123", "nuscenes-00000-x")
    assert list(read_frames(path)) == recs
    meta = read_shard_metadata(path)
    assert meta["schema_version"] == SCHEMA_VERSION and meta["version"] == __version__
    assert meta["config_hash"] == "abc123" and meta["shard_id"] == "nuscenes-00000-x"
    assert pq.read_schema(path).remove_metadata() == FRAME_SCHEMA
    assert not list(tmp_path.glob(".*")), "no temporary file is left behind"


def test_to_row_from_row_inverse():
    r = _record()
    assert from_row(FrameRecord, to_row(r)) == r
    assert schema_of(FrameRecord) == FRAME_SCHEMA
