"""Domain errors and the CLI exit codes they map to."""

from __future__ import annotations


class TELabelError(Exception):
    """Base of te-label's domain errors."""

    exit_code = 1


class ConfigError(TELabelError):
    """The run configuration or a command-line option is invalid."""

    exit_code = 2


class DatasetError(TELabelError):
    """The dataset root cannot be read as the named dataset (missing tables, wrong layout)."""

    exit_code = 3


class FrameError(TELabelError):
    """One frame cannot be labelled (bad image, LiDAR file, calibration or boxes).

    Recorded in that frame's shard row; the run goes on.
    """

    exit_code = 4

    def __init__(self, frame_token: str, message: str, path: object | None = None, stage: str = ""):
        self.frame_token = frame_token
        self.path = str(path) if path is not None else None
        self.stage = stage
        where = f" [{self.path}]" if self.path else ""
        super().__init__(f"frame {frame_token}: {message}{where}")


class StrictModeError(TELabelError):
    """``--strict`` was given and at least one frame failed."""

    exit_code = 5


class OutputError(TELabelError):
    """The output folder holds shards of another configuration."""

    exit_code = 6
