"""A nuScenes dataroot with several version folders: the error names the CLI option that picks one."""

from __future__ import annotations

import shutil

from conftest import run_cli


def test_several_versions_name_the_dataset_version_option(sample6, tmp_path):
    dataroot = tmp_path / "nuscenes"
    shutil.copytree(sample6 / "nuscenes", dataroot)
    (version,) = [p.name for p in dataroot.glob("v1.0-*")]
    shutil.copytree(dataroot / version, dataroot / "v1.0-trainval")  # a second version, as a full download has
    args = ("run", "--dataroot", dataroot, "--openlanev2", sample6 / "openlanev2", "--no-progress")

    proc = run_cli(*args, "--out", tmp_path / "a")
    assert proc.returncode == 3, proc.stderr  # DatasetError
    assert f"holds several versions ['{version}', 'v1.0-trainval']; name one with --dataset-version" in proc.stderr

    # the option the message names is the one the CLI takes: with it the run goes through
    proc = run_cli(*args, "--dataset-version", version, "--out", tmp_path / "b")
    assert proc.returncode == 0, proc.stderr
    assert "several versions" not in proc.stderr
