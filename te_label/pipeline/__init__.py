"""The labelling pipeline: the run configuration (``config``), the run folder (``run_folder``), and the
runner that chains the per-frame stages over a dataset (``runner``: plan, resume, executors).

Only the configuration and the run folder are imported here, so that consumers reading a run folder
do not load the runner.
"""

from te_label.pipeline.config import RunConfig, load_config
from te_label.pipeline.run_folder import RunFolder

__all__ = ["RunConfig", "load_config", "RunFolder"]
