"""The Arrow schemas of the shard tables, derived from the records.

The frames table's schema comes from ``FrameRecord``; each per-frame component (``COMPONENTS`` in
``te_label.pipeline.components``) has its own table, joined on ``frame_token``, whose schema
comes from its record type (the component class's ``schema_record_type`` when its row type
depends on options, e.g. the embedding size, else its ``record_type``).

The checked-in copies are ``schemas/frames.v{SCHEMA_VERSION}.json`` and
``schemas/<component>.v<its schema_version>.json``; regenerate them with ``te-label schema
schemas/`` (``make schemas``) after changing a record, and bump the version when the change is not
backwards compatible.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

from te_label.records import FrameRecord
from te_label.records.arrow import schema_of, schema_to_json

SCHEMA_VERSION = "1"
FRAME_SCHEMA = schema_of(FrameRecord)
SCHEMA_FILE = f"frames.v{SCHEMA_VERSION}.json"


def frame_schema_json() -> dict:
    return {"table": "frames", "schema_version": SCHEMA_VERSION, **schema_to_json(FRAME_SCHEMA)}


def component_class(stage: str) -> type:
    """The component class registered for a stage (imported, not instantiated)."""
    from te_label.pipeline.components import COMPONENTS

    module_name, cls_name = COMPONENTS[stage].split(":")
    return getattr(importlib.import_module(module_name), cls_name)


def component_schema_file(stage: str) -> str:
    cls = component_class(stage)
    return f"{cls.name}.v{cls.schema_version}.json"


def component_schema_json(stage: str) -> dict:
    cls = component_class(stage)
    record_type = getattr(cls, "schema_record_type", None) or cls.record_type
    return {"table": cls.name, "schema_version": cls.schema_version, **schema_to_json(schema_of(record_type))}


def write_schema_files(folder: Path) -> list[Path]:
    """Write the frames schema and every component's schema into ``folder``; returns the paths."""
    from te_label.pipeline.components import COMPONENTS

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    from te_label.aggregate.records import AGGREGATE_SCHEMA_FILE, aggregate_schema_json  # a post-pass table, not a component

    docs = [(SCHEMA_FILE, frame_schema_json())] + [(component_schema_file(s), component_schema_json(s)) for s in sorted(COMPONENTS)]
    docs.append((AGGREGATE_SCHEMA_FILE, aggregate_schema_json()))
    paths = []
    for name, doc in docs:
        path = folder / name
        path.write_text(json.dumps(doc, indent=2) + "\n")
        paths.append(path)
    return paths


def write_schema_file(folder: Path) -> Path:
    """Write all schema files (see ``write_schema_files``); returns the frames schema's path."""
    return write_schema_files(folder)[0]
