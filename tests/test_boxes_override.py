"""A boxes file named on the command line replaces a pipeline's detector (issue: --boxes with navsim.yaml)."""

from pathlib import Path

import pytest
import yaml

from te_label.foundation.errors import ConfigError
from te_label.pipeline.config import load_config

REPO = Path(__file__).resolve().parents[1]
DETECTOR_PIPELINES = sorted(
    p for p in (REPO / "pipelines").glob("*.yaml") if "detect" in (yaml.safe_load(p.read_text()).get("stages") or [])
)


def _cli(boxes, **more):
    return {"out": "/tmp/x", "dataroot": "/tmp/d", "boxes": str(boxes), "box_source": "boxes", **more}


def test_there_are_detector_pipelines():
    assert {p.name for p in DETECTOR_PIPELINES} >= {"navsim.yaml", "detect.yaml"}


@pytest.mark.parametrize("pipeline", DETECTOR_PIPELINES, ids=lambda p: p.name)
def test_boxes_file_drops_the_detect_stage_with_one_line(pipeline, tmp_path):
    said = []
    cfg = load_config(pipeline, _cli(tmp_path / "b.jsonl"), log=said.append)
    stages = [s for s in yaml.safe_load(pipeline.read_text())["stages"] if s != "detect"]
    assert cfg.box_source == "boxes" and list(cfg.stages) == stages
    assert len(said) == 1 and "detect stage is dropped" in said[0] and "b.jsonl" in said[0]
    # without the boxes file the pipeline is as written
    assert "detect" in load_config(pipeline, {"out": "/tmp/x", "dataroot": "/tmp/d"}, log=said.append).stages


def test_stages_named_on_the_command_line_are_kept(tmp_path):
    with pytest.raises(ConfigError, match="the detect stage and box_source: detector go together"):
        load_config(REPO / "pipelines" / "navsim.yaml", _cli(tmp_path / "b.jsonl", stages=["detect", "lift"]), log=print)
    cfg = load_config(REPO / "pipelines" / "navsim.yaml", _cli(tmp_path / "b.jsonl", stages=["lift"]), log=print)
    assert cfg.stages == ("lift",)
