"""The frame table's Arrow schema, derived from ``FrameRecord``.

The checked-in copy is ``schemas/frames.v{SCHEMA_VERSION}.json``; regenerate it with
``te-label schema schemas/`` (``make schemas``) after changing a record, and bump
``SCHEMA_VERSION`` when the change is not backwards compatible.
"""

from __future__ import annotations

import json
from pathlib import Path

from te_label.records import FrameRecord
from te_label.records.arrow import schema_of, schema_to_json

SCHEMA_VERSION = "1"
FRAME_SCHEMA = schema_of(FrameRecord)
SCHEMA_FILE = f"frames.v{SCHEMA_VERSION}.json"


def frame_schema_json() -> dict:
    return {"table": "frames", "schema_version": SCHEMA_VERSION, **schema_to_json(FRAME_SCHEMA)}


def write_schema_file(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / SCHEMA_FILE
    path.write_text(json.dumps(frame_schema_json(), indent=2) + "\n")
    return path
