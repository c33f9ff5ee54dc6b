"""Per-frame Parquet shards: schema derived from the records, atomic writes, readers."""

from te_label.io.shards.reader import read_frames, read_shard_metadata, shard_files
from te_label.io.shards.schema import FRAME_SCHEMA, SCHEMA_VERSION, frame_schema_json
from te_label.io.shards.writer import write_records, write_rows

__all__ = [
    "FRAME_SCHEMA",
    "SCHEMA_VERSION",
    "frame_schema_json",
    "write_records",
    "write_rows",
    "read_frames",
    "read_shard_metadata",
    "shard_files",
]
