"""Re-lift a labelled run with other fusion methods, for comparisons (``te-label eval-3d --fusion``).

Each variant is the run's own configuration with only ``fusion.method`` changed, written under
``RUN/fusion/<method>/`` (resumable); with a dense depth backend and ``depth.cache_dir`` set the
network does not run again.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

from te_label.foundation.errors import ConfigError, OutputError
from te_label.pipeline.run_folder import RunFolder
from te_label.runs.job import run_job
from te_label.stages.lift.fuse import FUSION_METHODS


def fusion_variants(run_dir: str | Path, methods: Sequence[str], log: Callable[[str], None] = lambda m: None) -> dict[str, Path]:
    """Method -> run folder: the run itself for its own method, else a re-lift under RUN/fusion/<method>/."""
    folder = RunFolder(run_dir)
    unknown = [m for m in methods if m not in FUSION_METHODS]
    if unknown:
        raise ConfigError(f"unknown fusion method(s) {unknown} (known: {sorted(FUSION_METHODS)})")
    if not folder.has_config():
        raise ConfigError(
            f"{folder.path} has no {folder.config_path.name}, so it cannot be re-lifted with other fusion methods; "
            "give several run folders instead"
        )
    try:
        base = folder.config()
    except OutputError as exc:
        raise ConfigError(str(exc)) from None
    out: dict[str, Path] = {}
    for m in methods:
        if m == base.fusion.method:
            out[m] = folder.path
            continue
        target = folder.fusion_dir(m)
        cfg = base.replace(out=str(target), fusion={"method": m}, force=False, progress=False)
        log(f"lifting {folder.path} with fusion method {m} into {target}")
        run_job(cfg, log=log)
        out[m] = target
    return out
