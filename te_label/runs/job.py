"""The whole job of ``te-label run``: label the frames, then the post-passes the configuration asks for.

``te_label.pipeline.run`` labels (frames shards and per-frame component tables); the passes over
the finished folder live in this layer, so the job that chains both lives here too.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Callable, Optional

from te_label.pipeline.config import RunConfig
from te_label.pipeline.runner import PostPass, RunSummary, run


def aggregate_run(out: Path, **kwargs: Any) -> Optional[dict]:
    """``te_label.runs.aggregate.aggregate_run``, imported when a run aggregates.

    Function-local: the aggregation pulls in scipy.optimize (~1-1.9 s of imports on the 2-core
    machine), which a run with --no-aggregate (or one whose labelling fails) never needs.
    """
    from te_label.runs.aggregate import aggregate_run as run_aggregation

    return run_aggregation(out, **kwargs)


def _aggregate(out: Path, cfg: RunConfig, log: Callable[[str], None]) -> Optional[dict]:
    return aggregate_run(out, force=cfg.force, log=log)  # skips the files it already wrote


def post_passes_of(cfg: RunConfig) -> list[PostPass]:
    return [("aggregate", _aggregate)] if cfg.aggregate else []


def run_job(cfg: RunConfig, log: Callable[[str], None] = lambda m: print(m, file=sys.stderr)) -> RunSummary:
    """Label ``cfg``'s frames and run its post-passes (aggregation unless ``cfg.aggregate`` is False)."""
    return run(cfg, log=log, post_passes=post_passes_of(cfg))
