"""The detector shipped with te-label (``te-label-sample``) and the model card beside weights.

``te-label-sample`` is a yolo26n trained by ``te-label train-detector`` on a generated sample
(seed 11, 160 frames; ``scripts/build_sample_detector.py`` rebuilds it). Here it detects on
``sample6`` (seed 3, another world it never saw) at its card's input size, with no --model and
no --imgsz: the defaults a user gets. Bounds are below what was measured when the model was
built (below); a model that does not generalise beyond its training scenes fails.
"""

import json
import shutil

import pytest
import yaml

from conftest import REPO, run_cli
from detect_common import boxes_rows, recall
from te_label.errors import ConfigError
from te_label.shards.reader import read_table

# measured when the shipped model was built (torch 2.14.1 CPU, Ultralytics 8.4.190): sample6 has 91
# TEs; 97 boxes, class-agnostic recall 0.90, class-aware 0.75, precision 0.85; card mAP50 0.77
RECALL_BOUND = 0.8  # class-agnostic, IoU >= 0.5 one-to-one, conf 0.25, on sample6
CLASS_RECALL_BOUND = 0.65  # class-aware, same matching
PRECISION_BOUND = 0.7  # matched boxes / boxes, class-agnostic
HELD_OUT_MAP50_BOUND = 0.7  # the card's own held-out measurement (eval-detect on seed 21)


def test_the_builtin_model_ships_in_the_package_with_its_card():
    from te_label.detect.yolo import BUILTIN_MODELS, builtin_model_path, read_model_card, resolve_model

    path = builtin_model_path("te-label-sample")
    assert resolve_model("te-label-sample") == str(path)
    assert path.parent == REPO / "te_label" / "detect" / "weights" and path.name == BUILTIN_MODELS["te-label-sample"]
    assert 1e6 < path.stat().st_size < 10e6  # a few MB
    card = read_model_card(path)
    assert card["name"] == "te-label-sample" and card["detect_imgsz"] == 1600
    assert "generated sample" in card["note"] and "OpenLane-V2" in card["note"]
    assert card["trained_on"]["sample_seed"] not in (0, 3)  # not the worlds the tests and demo detect on
    assert card["held_out"]["gt"] > 100 and card["held_out"]["mAP50"] >= HELD_OUT_MAP50_BOUND  # measured when it was built
    # the package data declaration ships it in a wheel too
    pyproject = (REPO / "pyproject.toml").read_text()
    assert '"detect/weights/*.pt"' in pyproject and '"detect/weights/*.json"' in pyproject


def test_detect_with_the_defaults_uses_the_builtin_model_and_finds_the_tes(sample6, tmp_path, capsys):
    import pyarrow.parquet as pq

    truth = pq.read_table(sample6 / "truth.parquet").to_pylist()
    out, summary_path = tmp_path / "boxes.jsonl", tmp_path / "summary.json"
    proc = run_cli("detect", "--dataroot", sample6 / "nuscenes", "--out", out, "--no-progress",
                   "--summary-json", summary_path, check=True)
    assert "built-in te-label-sample" in proc.stderr and "only knows te-label's generated sample" in proc.stderr
    settings = json.loads(summary_path.read_text())["settings"]
    assert settings["model"] == "te-label-sample" and settings["model_card"] == "te-label-sample"
    assert settings["imgsz"] == 1600 and settings["conf"] == 0.25  # the card's size
    rows = boxes_rows(out)
    preds = [(r["frame_token"], r["class_id"], (r["x_min"], r["y_min"], r["x_max"], r["y_max"]), r["score"])
             for r in rows if r["x_min"] is not None]
    agnostic, aware = recall(truth, preds, class_aware=False), recall(truth, preds, class_aware=True)
    precision = agnostic * len(truth) / max(1, len(preds))
    with capsys.disabled():
        print(f"\n[builtin] sample6 TEs {len(truth)}, boxes {len(preds)}: recall {agnostic:.3f}, class-aware {aware:.3f}, "
              f"precision {precision:.3f}")
    assert agnostic >= RECALL_BOUND and aware >= CLASS_RECALL_BOUND and precision >= PRECISION_BOUND


def test_run_with_the_detect_stage_and_no_model_writes_shards(sample6, tmp_path):
    pipeline = yaml.safe_load((REPO / "pipelines" / "detect.yaml").read_text())
    assert pipeline["detect"]["model"] is None and pipeline["detect"]["imgsz"] is None
    run = tmp_path / "run"
    proc = run_cli("run", "--pipeline", REPO / "pipelines" / "detect.yaml", "--dataroot", sample6 / "nuscenes",
                   "--out", run, "--limit", "2", "--no-progress", "--no-aggregate")
    assert proc.returncode == 0, proc.stderr
    assert "built-in te-label-sample" in proc.stderr
    rows = read_table(run).to_pylist()
    assert len(rows) == 2 and all(r["status"] == "ok" for r in rows)
    tes = [te for r in rows for te in r["tes"]]
    assert tes and all(te["te_id"].startswith("CAM_FRONT:") and 0.25 <= te["score"] < 1.0 for te in tes)


@pytest.fixture(scope="module")
def weights_copy(tmp_path_factory):
    from te_label.detect.yolo import builtin_model_path

    d = tmp_path_factory.mktemp("weights")
    shutil.copyfile(builtin_model_path("te-label-sample"), d / "m.pt")
    return d / "m.pt"


def test_the_model_card_sets_the_default_input_size_and_an_explicit_one_wins(weights_copy):
    from te_label.detect.yolo import DEFAULT_IMGSZ, YoloDetector

    assert YoloDetector(str(weights_copy)).imgsz == DEFAULT_IMGSZ  # no card beside it
    weights_copy.with_suffix(".json").write_text(json.dumps({"te_label_model_card": 1, "name": "m", "detect_imgsz": 960}))
    assert YoloDetector(str(weights_copy)).imgsz == 960
    assert YoloDetector(str(weights_copy), imgsz=640).imgsz == 640
    weights_copy.with_suffix(".json").write_text(json.dumps({"something": "else", "detect_imgsz": 960}))
    assert YoloDetector(str(weights_copy)).imgsz == DEFAULT_IMGSZ  # not a te-label card: ignored


@pytest.mark.parametrize("text", ['{"te_label_model_card": 1, "detect_imgsz": "big"}', "{not json"])
def test_a_bad_model_card_is_an_error_naming_it(weights_copy, text):
    from te_label.detect.yolo import YoloDetector

    card = weights_copy.with_suffix(".json")
    card.write_text(text)
    try:
        with pytest.raises(ConfigError, match=f"model card {card}"):
            YoloDetector(str(weights_copy))
    finally:
        card.unlink()
