"""Shared fixtures: the real data in ../shared/data, the generated sample, the CLI as a subprocess."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("TE_LABEL_SHARED_DATA", REPO.parent / "shared" / "data"))
NUSCENES_MINI = SHARED_DATA / "nuscenes-mini-1"
NUSCENES_MINI_OLV2 = SHARED_DATA / "nuscenes-mini-1-openlanev2"
TE_LABEL = Path(sys.executable).parent / "te-label"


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
    """The built-in sample, 20 frames, seed 0 (read-only: copy before corrupting)."""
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


@pytest.fixture
def sample6_copy(sample6, tmp_path) -> Path:
    dst = tmp_path / "sample"
    shutil.copytree(sample6, dst)
    return dst


def run_cli(*args: str, timeout: float = 300, check: bool = False) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.run([str(TE_LABEL), *map(str, args)], capture_output=True, text=True, timeout=timeout, env=env)
    if check and proc.returncode != 0:
        raise AssertionError(f"te-label {' '.join(map(str, args))} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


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
def sample_realistic(tmp_path_factory) -> Path:
    """The realistic sample (``--realism realistic``), 20 frames, seed 0 (read-only)."""
    from te_label.sample import generate_sample

    out = tmp_path_factory.mktemp("sample_realistic")
    generate_sample(out, frames=20, seed=0, realism="realistic")
    return out
