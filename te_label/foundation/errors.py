"""Domain errors and the CLI exit codes they map to.

Every exit code of ``te-label`` is defined in this module: each error class carries its
``exit_code`` (its docstring says when), and the codes that are not errors
are in ``OTHER_EXIT_CODES``. ``scripts/exit_codes.py`` prints the table of docs/cli.md from
them, and a test checks that the page and this module agree.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_INTERRUPTED = 130

# the exit codes that are not errors, with their meaning (for the table in docs/cli.md)
OTHER_EXIT_CODES = {
    EXIT_OK: "The command finished. Frames that could not be labelled are recorded in their rows (`status` `error`) and counted in the summary.",
    EXIT_INTERRUPTED: "Interrupted (Ctrl-C); the shards already written are kept, and rerunning the same command resumes.",
}


class TELabelError(Exception):
    """An error of te-label's with no more specific class.

    An unexpected Python exception (a bug: please report it) also exits 1, with its traceback.
    """

    exit_code = 1


class ConfigError(TELabelError):
    """The run configuration or a command-line option is invalid.

    Typer's own usage errors (an unknown option, a missing argument) exit 2 as well.
    """

    exit_code = 2


class DatasetError(TELabelError):
    """The dataset root cannot be read as the named dataset (missing tables, wrong layout)."""

    exit_code = 3


class FrameError(TELabelError):
    """One frame cannot be labelled (bad image, LiDAR file, calibration or boxes).

    Where frames are processed in a batch it is recorded in that frame's row and the batch goes on;
    the exit code is seen only where it escapes a command.
    """

    exit_code = 4

    def __init__(self, frame_token: str, message: str, path: object | None = None, stage: str = ""):
        self.frame_token = frame_token
        self.path = str(path) if path is not None else None
        self.stage = stage
        where = f" [{self.path}]" if self.path else ""
        super().__init__(f"frame {frame_token}: {message}{where}")


class StrictModeError(TELabelError):
    """``--strict`` was given and a frame failed (the first failure stops the command)."""

    exit_code = 5


class OutputError(TELabelError):
    """The output folder cannot take this run, or a run folder lacks or garbles what the command reads.

    Refused, with nothing deleted: shards of another configuration, shards outside this run's selection
    (`--prune` removes them), inputs changed since the labels were written, a folder in use by another run.
    Also a run folder without its configuration or frames shards, or with an unreadable shard, given to a
    post-pass or consumer.
    """

    exit_code = 6


class UnitsFailedError(TELabelError):
    """Some units failed (after their retries where a retry can help); the others were written (``failed_units`` in ``run.json``).

    Also a file of the run that cannot be written (disk full, permissions): the message names it, and no
    temporary file is left.
    """

    exit_code = 7
