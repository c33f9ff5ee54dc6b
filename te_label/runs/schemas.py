"""Every table's checked-in schema: frames, the per-frame components, the post-pass tables.

Each per-frame component (``COMPONENTS`` in ``te_label.pipeline.components``) has its own table,
joined on ``frame_token``, whose schema comes from its record type (the component class's
``schema_record_type`` when its row type depends on options, e.g. the embedding size, else its
``record_type``). Post-pass tables (aggregation) are listed here too. This module sits in the
``runs`` layer because it is the lowest one that sees every table's record.

The checked-in copies are ``schemas/frames.v<N>.json``, ``schemas/<component>.v<its
schema_version>.json`` and ``schemas/aggregate.v<N>.json``; regenerate them with ``te-label schema
schemas/`` (``make schemas``) after changing a record, and bump the version when the change is not
backwards compatible.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

from te_label.foundation.records.arrow import schema_of, schema_to_json
from te_label.io.shards.schema import SCHEMA_FILE, frame_schema_json
from te_label.pipeline.components import COMPONENTS
from te_label.runs.aggregate.records import AGGREGATE_SCHEMA_FILE, aggregate_schema_json


def component_class(stage: str) -> type:
    """The component class registered for a stage (imported, not instantiated)."""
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
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)

    docs = [(SCHEMA_FILE, frame_schema_json())] + [
        (component_schema_file(s), component_schema_json(s)) for s in sorted(COMPONENTS)
    ]
    docs.append((AGGREGATE_SCHEMA_FILE, aggregate_schema_json()))
    paths = []
    for name, doc in docs:
        path = folder / name
        path.write_text(json.dumps(doc, indent=2) + "\n")
        paths.append(path)
    return paths
