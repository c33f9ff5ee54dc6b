"""One labelled run of the sample20 fixture, shared by the planner/consume test modules.

``labelled_sample20(sample20, tmp_path_factory)`` runs ``te-label run`` once per test session
(the first module that asks) and returns the run folder; treat it as read-only (copy it first
to change anything).
"""

from __future__ import annotations

from pathlib import Path

from conftest import run_cli

_RUNS: dict[str, Path] = {}


def labelled_sample20(sample20: Path, tmp_path_factory) -> Path:
    key = str(sample20)
    if key not in _RUNS:
        out = tmp_path_factory.mktemp("consume_run") / "run"
        run_cli(
            "run",
            "--pipeline",
            "pipelines/nuscenes.yaml",
            "--dataroot",
            sample20 / "nuscenes",
            "--openlanev2",
            sample20 / "openlanev2",
            "--out",
            out,
            "--frames-per-shard",
            "8",
            "--no-progress",
            check=True,
        )
        _RUNS[key] = out
    return _RUNS[key]
