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
from conftest import REPO, need, run_cli
from detect_common import boxes_rows, recall

from te_label.foundation.errors import ConfigError
from te_label.foundation.records.classes import TE_CLASSES
from te_label.io.shards.reader import read_table

# measured when the shipped model was built (torch 2.14.1 CPU, Ultralytics 8.4.190) on the easy sample6
# (the default realism then): 91 TEs; 97 boxes, class-agnostic recall 0.90, class-aware 0.75, precision
# 0.85; card mAP50 0.77. sample6 is now the realistic one (real sizes, backplates, occluders, jittered
# boxes), which the model, trained on easy scenes, never saw: 78 TEs, 88 boxes, recall 0.94, class-aware
# 0.89, precision 0.83. The bounds say what the test is about, not either measurement: the model finds
# most TEs of a world it never saw (recall 0.8), mostly with the right class (0.65), with few spurious
# boxes (precision 0.7). The model rebuilt for issue 18 (18 epochs from the previous weights on the
# realistic sample in randomised looks) gives eval-detect mAP50 0.77 / DET_t 0.82 on sample6 (the
# previous model 0.88 / 0.92) and 0.70 / 0.74 on the held-out look (the previous model 0.38 / 0.40);
# on sample6 at conf 0.25: 99 boxes, recall 0.96, class-aware 0.86, precision 0.76. Its next round (9 epochs on
# twice the scenes; held-out look with TTA 0.82 / DET_t 0.83 on 80 frames): 90 boxes, recall 0.97, class-aware
# 0.92, precision 0.84.
RECALL_BOUND = 0.8  # class-agnostic, IoU >= 0.5 one-to-one, conf 0.25, on sample6
CLASS_RECALL_BOUND = 0.65  # class-aware, same matching
PRECISION_BOUND = 0.7  # matched boxes / boxes, class-agnostic
HELD_OUT_MAP50_BOUND = 0.7  # the card's own held-out measurement (eval-detect on seed 21)
HELD_OUT_STYLE_MAP50_BOUND = 0.6  # the same on the held-out look (--style holdout), which training never drew

need("ultralytics", "cv2", extra="models")


def test_the_builtin_model_ships_in_the_package_with_its_card():
    from te_label.stages.detect.yolo import BUILTIN_MODELS, builtin_model_path, read_model_card, resolve_model

    path = builtin_model_path("te-label-sample")
    assert resolve_model("te-label-sample") == str(path)
    assert path.parent == REPO / "te_label" / "stages" / "detect" / "weights" and path.name == BUILTIN_MODELS["te-label-sample"]
    assert 1e6 < path.stat().st_size < 10e6  # a few MB
    card = read_model_card(path)
    assert card["name"] == "te-label-sample" and card["detect_imgsz"] == 1600
    assert "generated sample" in card["note"] and "OpenLane-V2" in card["note"]
    assert card["trained_on"]["sample_seed"] not in (0, 3)  # not the worlds the tests and demo detect on
    assert card["held_out"]["gt"] > 100 and card["held_out"]["mAP50"] >= HELD_OUT_MAP50_BOUND  # measured when it was built
    style = card["held_out_style"]
    assert style["style"] == "holdout" and style["gt"] > 100 and style["mAP50"] >= HELD_OUT_STYLE_MAP50_BOUND
    assert card["trained_on"]["style"] == "random"  # the held-out look is not the training look
    # per-class thresholds for `detect --threshold card`, chosen on a validation sample
    assert sorted(card["class_thresholds"]) == sorted(c.name for c in TE_CLASSES)
    assert all(0.0 < t < 1.0 for t in card["class_thresholds"].values())
    # the package data declaration ships it in a wheel too
    pyproject = (REPO / "pyproject.toml").read_text()
    assert '"stages/detect/weights/*.pt"' in pyproject and '"stages/detect/weights/*.json"' in pyproject


def test_detect_with_the_defaults_uses_the_builtin_model_and_finds_the_tes(sample6, tmp_path, capsys):
    import pyarrow.parquet as pq

    truth = pq.read_table(sample6 / "truth.parquet").to_pylist()
    out, summary_path = tmp_path / "boxes.jsonl", tmp_path / "summary.json"
    proc = run_cli(
        "detect", "--dataroot", sample6 / "nuscenes", "--out", out, "--no-progress", "--summary-json", summary_path, check=True
    )
    assert "built-in te-label-sample" in proc.stderr and "only knows te-label's generated sample" in proc.stderr
    settings = json.loads(summary_path.read_text())["settings"]
    assert settings["model"] == "te-label-sample" and settings["model_card"] == "te-label-sample"
    assert settings["imgsz"] == 1600 and settings["conf"] == 0.25  # the card's size
    rows = boxes_rows(out)
    preds = [
        (r["frame_token"], r["class_id"], (r["x_min"], r["y_min"], r["x_max"], r["y_max"]), r["score"])
        for r in rows
        if r["x_min"] is not None
    ]
    agnostic, aware = recall(truth, preds, class_aware=False), recall(truth, preds, class_aware=True)
    precision = agnostic * len(truth) / max(1, len(preds))
    with capsys.disabled():
        print(
            f"\n[builtin] sample6 TEs {len(truth)}, boxes {len(preds)}: recall {agnostic:.3f}, class-aware {aware:.3f}, "
            f"precision {precision:.3f}"
        )
    assert agnostic >= RECALL_BOUND and aware >= CLASS_RECALL_BOUND and precision >= PRECISION_BOUND


def test_run_with_the_detect_stage_and_no_model_writes_shards(sample6, tmp_path):
    pipeline = yaml.safe_load((REPO / "pipelines" / "detect.yaml").read_text())
    assert pipeline["detect"]["model"] is None and pipeline["detect"]["imgsz"] is None
    run = tmp_path / "run"
    proc = run_cli(
        "run",
        "--pipeline",
        REPO / "pipelines" / "detect.yaml",
        "--dataroot",
        sample6 / "nuscenes",
        "--out",
        run,
        "--limit",
        "2",
        "--no-progress",
        "--no-aggregate",
    )
    assert proc.returncode == 0, proc.stderr
    assert "built-in te-label-sample" in proc.stderr
    rows = read_table(run).to_pylist()
    assert len(rows) == 2 and all(r["status"] == "ok" for r in rows)
    tes = [te for r in rows for te in r["tes"]]
    assert tes and all(te["te_id"].startswith("CAM_FRONT:") and 0.25 <= te["score"] < 1.0 for te in tes)


@pytest.fixture(scope="module")
def weights_copy(tmp_path_factory):
    from te_label.stages.detect.yolo import builtin_model_path

    d = tmp_path_factory.mktemp("weights")
    shutil.copyfile(builtin_model_path("te-label-sample"), d / "m.pt")
    return d / "m.pt"


def test_the_model_card_sets_the_default_input_size_and_an_explicit_one_wins(weights_copy):
    from te_label.stages.detect.yolo import DEFAULT_IMGSZ, YoloDetector

    assert YoloDetector(str(weights_copy)).imgsz == DEFAULT_IMGSZ  # no card beside it
    weights_copy.with_suffix(".json").write_text(json.dumps({"te_label_model_card": 1, "name": "m", "detect_imgsz": 960}))
    assert YoloDetector(str(weights_copy)).imgsz == 960
    assert YoloDetector(str(weights_copy), imgsz=640).imgsz == 640
    weights_copy.with_suffix(".json").write_text(json.dumps({"something": "else", "detect_imgsz": 960}))
    assert YoloDetector(str(weights_copy)).imgsz == DEFAULT_IMGSZ  # not a te-label card: ignored


@pytest.mark.parametrize("text", ['{"te_label_model_card": 1, "detect_imgsz": "big"}', "{not json"])
def test_a_bad_model_card_is_an_error_naming_it(weights_copy, text):
    from te_label.stages.detect.yolo import YoloDetector

    card = weights_copy.with_suffix(".json")
    card.write_text(text)
    try:
        with pytest.raises(ConfigError, match=f"model card {card}"):
            YoloDetector(str(weights_copy))
    finally:
        card.unlink()


@pytest.mark.parametrize("imgsz", [1600, 1000, 640])
def test_letterboxing_in_the_decode_workers_gives_ultralytics_own_boxes(sample6, imgsz):
    """The stage letterboxes where it decodes; its boxes equal ``model.predict`` on the raw image."""
    import numpy as np

    from te_label.io.datasets.nuscenes import NuScenesAdapter
    from te_label.stages.detect.yolo import YoloDetector, decode_bgr

    adapter = NuScenesAdapter(sample6 / "nuscenes")
    key = adapter.frame_keys()[0]
    image = decode_bgr(adapter.load_frame(key).camera("CAM_FRONT"), key.frame_token)
    images = [image, np.ascontiguousarray(image[:, 500:1100])]  # landscape and portrait
    det = YoloDetector("te-label-sample", imgsz=imgsz, conf=0.1)
    assert det.imgsz % det.stride == 0 and det.imgsz >= imgsz  # rounded up as Ultralytics does
    prepared = [det.prepare(im) for im in images]
    for p in prepared:
        assert p[0].pixels.shape[0] % det.stride == 0 and p[0].pixels.shape[1] % det.stride == 0
        assert max(p[0].pixels.shape[:2]) == det.imgsz
    mine = det.detect_prepared(prepared)
    # one image per call, as the stage on the CPU (batch 1); a call with images of two shapes pads both square
    theirs = [
        det.model.predict(im, imgsz=det.imgsz, conf=0.1, iou=det.iou, max_det=det.max_det, verbose=False)[0] for im in images
    ]
    # landscape: the same boxes; portrait: within half a pixel (te-label maps back with the exact
    # rounded resize and the padding it applied; Ultralytics recomputes them from the sizes)
    for m, r, tolerance_px in zip(mine, theirs, (0.01, 0.5)):
        ref = r.boxes.xyxy.cpu().numpy()
        assert len(m) == len(ref) > 0
        a, b = m.xyxy[np.lexsort(m.xyxy.T[::-1])], ref[np.lexsort(ref.T[::-1])]
        assert np.abs(a - b).max() < tolerance_px


@pytest.mark.parametrize("shape,imgsz", [((900, 1600), 1280), ((1080, 1920), 640), ((900, 600), 640), ((360, 640), 1280)])
def test_letterbox_geometry_round_trips(shape, imgsz):
    """A rectangle drawn in the image is found in the letterboxed pixels and maps back onto itself."""
    import numpy as np

    from te_label.stages.detect.yolo import letterbox

    h, w = shape
    image = np.zeros((h, w, 3), dtype=np.uint8)
    x0, y0, x1, y1 = int(w * 0.3), int(h * 0.2), int(w * 0.7), int(h * 0.9)
    image[y0:y1, x0:x1] = 255
    lb = letterbox(image, imgsz)
    H, W = lb.pixels.shape[:2]
    assert max(H, W) == imgsz and H % 32 == 0 and W % 32 == 0
    assert (lb.pixels[: lb.top_px] == 114).all() and (lb.pixels[:, : lb.left_px] == 114).all()  # grey padding
    ys, xs = np.nonzero(lb.pixels[..., 0] > 200)
    found = np.array([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], dtype=float)
    back = lb.to_image(found)[0]
    assert np.abs(back - [x0, y0, x1, y1]).max() <= 1.0 / min(lb.ratio_x, lb.ratio_y) + 0.5  # a network pixel


def test_detect_with_the_builtin_cards_thresholds_keeps_only_boxes_above_them(sample6, tmp_path):
    from te_label.stages.detect.yolo import builtin_model_path, read_model_card

    th = read_model_card(builtin_model_path("te-label-sample"))["class_thresholds"]
    common = ["detect", "--dataroot", sample6 / "nuscenes", "--no-progress", "--limit", "2"]
    run_cli(*common, "--out", tmp_path / "all.jsonl", "--conf", "0.05", check=True)
    run_cli(*common, "--out", tmp_path / "card.jsonl", "--threshold", "card", check=True)
    every = [r for r in boxes_rows(tmp_path / "all.jsonl") if r["class_id"] is not None]
    kept = [r for r in boxes_rows(tmp_path / "card.jsonl") if r["class_id"] is not None]
    assert kept and all(r["score"] >= th[r["class_name"]] - 1e-9 for r in kept)
    assert len(kept) == sum(r["score"] >= th[r["class_name"]] for r in every) < len(every)
