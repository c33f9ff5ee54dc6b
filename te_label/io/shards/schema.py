"""The Arrow schemas of the shard tables, derived from the records.

The frames table's schema comes from ``FrameRecord``. The other tables (per-frame components,
post-pass tables) derive theirs the same way; ``te_label.runs.schemas`` writes them all.

The checked-in copy is ``schemas/frames.v{SCHEMA_VERSION}.json``; regenerate with ``te-label schema
schemas/`` (``make schemas``) after changing a record, and bump the version when the change is not
backwards compatible.
"""

from __future__ import annotations

from te_label.foundation.records import FrameRecord
from te_label.foundation.records.arrow import schema_of, schema_to_json

SCHEMA_VERSION = "2"  # 2: elements gained error_bound_90_m and depth_quality (robust fusion rule)
FRAME_SCHEMA = schema_of(FrameRecord)
SCHEMA_FILE = f"frames.v{SCHEMA_VERSION}.json"


def frame_schema_json() -> dict:
    return {"table": "frames", "schema_version": SCHEMA_VERSION, **schema_to_json(FRAME_SCHEMA)}
