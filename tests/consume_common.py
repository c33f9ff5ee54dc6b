"""One labelled run of the sample20 fixture, shared by the planner/consume test modules.

``labelled_sample20(sample20, tmp_path_factory)`` returns the run folder of conftest's session run
(``te-label run`` once per test session, the first module that asks); treat it as read-only (copy
it first to change anything).
"""

from __future__ import annotations

from pathlib import Path

from conftest import labelled_sample20_run


def labelled_sample20(sample20: Path, tmp_path_factory) -> Path:
    return labelled_sample20_run(sample20, tmp_path_factory)[0]
