"""Shared fixtures: the real data in ../shared/data, the generated sample, one labelled run of it, the CLI.

``run_cli`` runs the Typer app in this process (``typer.testing.CliRunner``) unless the process
itself is the point (kill/resume, worker processes, the exit code of the installed console
script): ``run_cli(..., subprocess=True)`` then runs the ``te-label`` entry point.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess as _subprocess
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("TE_LABEL_SHARED_DATA", REPO.parent / "shared" / "data"))
NUSCENES_MINI = SHARED_DATA / "nuscenes-mini-1"
NUSCENES_MINI_OLV2 = SHARED_DATA / "nuscenes-mini-1-openlanev2"
TE_LABEL = Path(sys.executable).parent / "te-label"


def need(*modules: str, extra: str) -> None:
    """Skip unless the optional packages are installed (``te-label[EXTRA]``; the core profile has none).

    In a test or fixture it skips that test; at module level, the module. The reason names the
    caller (pytest reports the skip at this line).
    """
    caller = sys._getframe(1)
    where = f"{Path(caller.f_code.co_filename).name}:{caller.f_lineno}"
    for name in modules:
        pytest.importorskip(name, reason=f"{where} needs {name}, an optional dependency (te-label[{extra}]); not installed here")


@pytest.fixture(scope="session")
def nuscenes_mini() -> Path:
    if not (NUSCENES_MINI / "v1.0-mini" / "sample.json").is_file():
        pytest.skip(f"real nuScenes keyframe not present at {NUSCENES_MINI} (shared data folder absent)")
    return NUSCENES_MINI


@pytest.fixture(scope="session")
def nuscenes_mini_olv2() -> Path:
    if not any(NUSCENES_MINI_OLV2.rglob("info/*.json")):
        pytest.skip(f"OpenLane-V2 annotation of the real keyframe not present at {NUSCENES_MINI_OLV2}")
    return NUSCENES_MINI_OLV2


@pytest.fixture(scope="session")
def sample20(tmp_path_factory) -> Path:
    """The built-in sample (the default realism: realistic), 20 frames, seed 0 (read-only: copy before corrupting)."""
    from te_label.sample import generate_sample

    out = tmp_path_factory.mktemp("sample20")
    generate_sample(out, frames=20, seed=0)
    return out


@pytest.fixture(scope="session")
def sample6(tmp_path_factory) -> Path:
    from te_label.sample import generate_sample

    out = tmp_path_factory.mktemp("sample6")
    generate_sample(out, frames=6, seed=3, frames_per_scene=6)
    return out


_LABELLED_SAMPLE20: dict = {}


def labelled_sample20_run(sample20: Path, tmp_path_factory) -> tuple:
    """``te-label run --pipeline pipelines/nuscenes.yaml`` on sample20, 8 frames per shard, once per
    session: (run folder, CliResult). Read-only: copy the folder before changing anything in it."""
    key = str(sample20)
    if key not in _LABELLED_SAMPLE20:
        out = tmp_path_factory.mktemp("sample20_run") / "run"
        proc = run_cli(
            "run",
            "--pipeline",
            REPO / "pipelines" / "nuscenes.yaml",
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
        _LABELLED_SAMPLE20[key] = (out, proc)
    return _LABELLED_SAMPLE20[key]


@pytest.fixture(scope="session")
def sample20_run(sample20, tmp_path_factory) -> tuple:
    """The labelled sample20 run shared by the test modules that only read it: (run folder, CliResult)."""
    return labelled_sample20_run(sample20, tmp_path_factory)


@pytest.fixture
def sample6_copy(sample6, tmp_path) -> Path:
    dst = tmp_path / "sample"
    shutil.copytree(sample6, dst)
    return dst


@dataclass
class CliResult:
    """What a test reads of a CLI call, in process or as a subprocess (the names of ``CompletedProcess``)."""

    args: list
    returncode: int
    stdout: str
    stderr: str


def run_cli(*args: str, timeout: float = 300, check: bool = False, subprocess: bool = False) -> CliResult:
    """``te-label ARGS``: in this process by default; ``subprocess=True`` runs the installed console script
    (``timeout`` applies to it; in process, pytest-timeout's limit holds)."""
    argv = [str(a) for a in args]
    if subprocess:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = _subprocess.run([str(TE_LABEL), *argv], capture_output=True, text=True, timeout=timeout, env=env)
        result = CliResult(proc.args, proc.returncode, proc.stdout, proc.stderr)
    else:
        result = _run_in_process(argv)
    if check and result.returncode != 0:
        raise AssertionError(f"te-label {' '.join(argv)} exited {result.returncode}\n{result.stdout}\n{result.stderr}")
    return result


class _CurrentStream:
    """Writes to whatever ``sys.<name>`` is now (a logging handler that outlived a CliRunner capture)."""

    def __init__(self, name: str) -> None:
        self.name = name

    def write(self, text: str) -> int:
        return getattr(sys, self.name).write(text)

    def flush(self) -> None:
        getattr(sys, self.name).flush()


def _rebind_stale_log_handlers() -> None:
    # A library imported during a call (Ultralytics) binds a StreamHandler to the sys.stdout of that
    # moment, the runner's capture, closed afterwards; point it at the current stream instead, so
    # that later calls capture its lines as a fresh process would print them.
    loggers = [logging.getLogger(), *(lg for lg in logging.Logger.manager.loggerDict.values() if isinstance(lg, logging.Logger))]
    for lg in loggers:
        for h in lg.handlers:
            stream = getattr(h, "stream", None)
            if isinstance(h, logging.StreamHandler) and getattr(stream, "closed", False):
                with h.lock:  # not setStream(): it flushes the closed stream first
                    h.stream = _CurrentStream("stderr" if "err" in str(getattr(stream, "name", "")) else "stdout")


def _run_in_process(argv: list) -> CliResult:
    """The Typer app through CliRunner, with the process state a fresh interpreter would start from
    restored afterwards (environment, working folder, te-label's once-per-process offline setup)."""
    from typer.testing import CliRunner

    from te_label.cli import app
    from te_label.stages.detect import offline

    env, cwd, offline_done = dict(os.environ), os.getcwd(), offline._done
    try:
        res = CliRunner().invoke(app, argv, prog_name="te-label")
    finally:
        os.chdir(cwd)
        os.environ.clear()
        os.environ.update(env)
        offline._done = offline_done
        _rebind_stale_log_handlers()
    stderr = res.stderr
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        # what the interpreter prints for an uncaught exception (exit code 1, as CliRunner reports)
        stderr += "".join(traceback.format_exception(*res.exc_info))
    return CliResult(["te-label", *argv], res.exit_code, res.stdout, stderr)


def sample_config(sample: Path, out: Path, frames_per_shard: int, **over):
    """The RunConfig that labels a generated sample (its nuscenes/ and openlanev2/) into ``out``, no progress bar."""
    from te_label.pipeline import load_config

    return load_config(
        None,
        {
            "out": str(out),
            "dataroot": str(sample / "nuscenes"),
            "openlanev2": str(sample / "openlanev2"),
            "frames_per_shard": frames_per_shard,
            "progress": False,
            **over,
        },
    )


def shard_tables(out: Path) -> dict:
    """The shards of a run folder as Arrow tables, by file name."""
    import pyarrow.parquet as pq

    from te_label.io.shards.reader import shard_files

    return {f.name: pq.read_table(f) for f in shard_files(out)}


@pytest.fixture(scope="session")
def sample_realistic(sample20) -> Path:
    """The realistic sample (``--realism realistic``), 20 frames, seed 0 (read-only): ``sample20``,
    since realistic is the default (the tests that use this name need the realistic one)."""
    from te_label.sample.realism import DEFAULT_REALISM, REALISM_REALISTIC

    assert DEFAULT_REALISM == REALISM_REALISTIC, "sample20 is no longer the realistic sample: generate one here"
    return sample20


@pytest.fixture(scope="session")
def sample20_easy(tmp_path_factory) -> Path:
    """The easy sample (``--realism easy``: every element at the size prior's size, nothing close
    behind, boxes 0-1.5 px loose), 20 frames, seed 0 (read-only), for tests of exact geometry."""
    from te_label.sample import generate_sample

    out = tmp_path_factory.mktemp("sample20_easy")
    generate_sample(out, frames=20, seed=0, realism="easy")
    return out
