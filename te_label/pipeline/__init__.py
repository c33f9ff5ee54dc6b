"""Run configuration and the runner that chains the stages over a dataset."""

from te_label.pipeline.config import RunConfig, load_config
from te_label.pipeline.runner import RunSummary, run

__all__ = ["RunConfig", "load_config", "RunSummary", "run"]
