"""RunFolder: the one owner of a run folder's layout, configuration and dataset."""

from __future__ import annotations

import json

import navsim_fixture as nf
import pytest
from conftest import sample_config

from te_label.foundation.errors import ConfigError, OutputError
from te_label.pipeline import RunFolder, load_config
from te_label.runs.job import run_job


@pytest.fixture(scope="module")
def labelled(sample6, tmp_path_factory):
    out = tmp_path_factory.mktemp("rf") / "run"
    cfg = sample_config(sample6, out, frames_per_shard=4)
    run_job(cfg, log=lambda m: None)
    return cfg, out


def test_layout_configuration_and_summary_round_trip(labelled):
    cfg, out = labelled
    folder = RunFolder(out / "shards")  # the shards/ folder names the same run
    assert folder.path == out and folder.config_path == out / "config.json"
    assert folder.config() == cfg and folder.config_hash() == cfg.config_hash()
    assert folder.config_values()["dataroot"] == cfg.dataroot
    assert [p.name for p in folder.require_shards()] == sorted(p.name for p in (out / "shards").glob("*.parquet"))
    assert len(folder.shard_files()) == 2  # 6 frames, 4 per shard
    assert folder.read_summary()["totals"]["frames"] == 6
    assert folder.fusion_dir("lidar-median") == out / "fusion" / "lidar-median"
    adapter = folder.open_dataset()
    assert tuple(adapter.cameras) == ("CAM_FRONT",) and len(adapter.frame_keys()) == 6


def test_a_folder_without_configuration_or_shards_says_so(tmp_path):
    folder = RunFolder(tmp_path)
    assert not folder.has_config() and folder.config_values() == {} and folder.shard_files() == []
    with pytest.raises(OutputError, match="no frames shards"):
        folder.require_shards()
    with pytest.raises(OutputError, match="config.json"):
        folder.config_document()
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(OutputError, match="cannot be read"):
        folder.config_values()
    (tmp_path / "config.json").write_text(json.dumps({"config_hash": "x", "config": {"dataset": "nuscenes"}}))
    with pytest.raises(ConfigError, match="names no dataroot"):
        folder.open_dataset()


def test_writes_are_atomic_and_leave_no_temporary_file(tmp_path):
    folder = RunFolder(tmp_path / "run")
    cfg = load_config(None, {"out": str(folder.path), "dataroot": "/data", "boxes": "b.jsonl"})
    folder.write_config(cfg, cfg.config_hash())
    folder.write_summary({"frames_planned": 3}, 1, 4)
    assert json.loads(folder.config_path.read_text())["config_hash"] == cfg.config_hash()
    assert json.loads((folder.path / "run.1-of-4.json").read_text()) == {"frames_planned": 3}
    assert sorted(p.name for p in folder.path.iterdir()) == ["config.json", "run.1-of-4.json"]


def test_a_navsim_run_without_camera_is_reopened_with_its_own_front_camera(tmp_path):
    """Aggregation used to ask the NAVSIM adapter for CAM_FRONT (refused) and fell back silently."""
    fixture = nf.write_navsim_fixture(tmp_path / "openscene")
    boxes = fixture.write_boxes(tmp_path / "boxes.jsonl")
    cfg = load_config(
        None,
        {
            "out": str(tmp_path / "run"),
            "dataset": "navsim",
            "dataroot": str(fixture.root),
            "boxes": str(boxes),
            "progress": False,
        },
    )
    assert cfg.cameras is None
    logs: list[str] = []
    summary = run_job(cfg, log=logs.append)
    assert summary.post_passes["aggregate"]["files"] >= 1
    assert not [m for m in logs if "calibration fitted from the shards" in m or "cannot be opened" in m], logs
    adapter = RunFolder(tmp_path / "run").open_dataset()
    assert tuple(adapter.cameras) == ("CAM_F0",)
