"""eval-detect: COCO mAP equal to pycocotools' on a hand-made case, DET_t and best-F1 by hand, the CLI."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import need, run_cli

from te_label.consumers.evaluation.detect import Box, evaluate_boxes

# three images, three classes: exact and loose matches, a duplicate, a wrong class, a miss,
# a class with predictions but no ground truth, tied scores across images
IMAGES = [("f0", "CAM_FRONT"), ("f1", "CAM_FRONT"), ("f2", "CAM_FRONT")]
TRUTH = [
    Box(IMAGES[0], 1, (100, 100, 120, 140)),
    Box(IMAGES[0], 1, (300, 100, 318, 136)),
    Box(IMAGES[0], 5, (500, 200, 540, 240)),
    Box(IMAGES[1], 1, (50, 60, 70, 100)),
    Box(IMAGES[1], 5, (700, 300, 730, 330)),
    Box(IMAGES[1], 5, (800, 300, 826, 326)),
    Box(IMAGES[2], 1, (10, 10, 30, 50)),
]
PREDS = [
    Box(IMAGES[0], 1, (101, 101, 121, 141), 0.95),  # IoU ~0.86
    Box(IMAGES[0], 1, (100, 100, 120, 140), 0.60),  # duplicate of the first: FP
    Box(IMAGES[0], 1, (303, 104, 320, 140), 0.70),  # loose: ~0.66
    Box(IMAGES[0], 5, (505, 205, 545, 245), 0.80),
    Box(IMAGES[0], 7, (500, 200, 540, 240), 0.50),  # a class without ground truth
    Box(IMAGES[1], 1, (52, 64, 74, 104), 0.70),  # tie with image 0's loose box
    Box(IMAGES[1], 5, (700, 300, 730, 330), 0.30),
    Box(IMAGES[1], 5, (900, 300, 930, 330), 0.90),  # FP above the TPs
    Box(IMAGES[2], 1, (12, 20, 32, 60), 0.40),  # IoU ~0.58
    Box(IMAGES[2], 5, (10, 10, 30, 50), 0.85),  # wrong class
]


def _pycocotools(truth, preds, images):
    need("pycocotools", extra="models")  # the reference implementation the mAP is checked against
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    img_id = {im: i + 1 for i, im in enumerate(sorted(images))}
    cats = sorted({b.class_id for b in truth} | {b.class_id for b in preds})
    gt = COCO()
    gt.dataset = {
        "images": [{"id": i} for i in img_id.values()],
        "categories": [{"id": c + 1} for c in cats],
        "annotations": [
            {
                "id": k + 1,
                "image_id": img_id[b.image],
                "category_id": b.class_id + 1,
                "iscrowd": 0,
                "area": (b.xyxy[2] - b.xyxy[0]) * (b.xyxy[3] - b.xyxy[1]),
                "bbox": [b.xyxy[0], b.xyxy[1], b.xyxy[2] - b.xyxy[0], b.xyxy[3] - b.xyxy[1]],
            }
            for k, b in enumerate(truth)
        ],
    }
    gt.createIndex()
    dt = gt.loadRes(
        [
            {
                "image_id": img_id[b.image],
                "category_id": b.class_id + 1,
                "score": b.score,
                "bbox": [b.xyxy[0], b.xyxy[1], b.xyxy[2] - b.xyxy[0], b.xyxy[3] - b.xyxy[1]],
            }
            for b in preds
        ]
    )
    ev = COCOeval(gt, dt, "bbox")
    ev.evaluate()
    ev.accumulate()
    ev.summarize()
    prec = ev.eval["precision"][:, :, :, 0, -1]  # T, R, K at area all, maxDets 100
    per_class = {}
    for k, c in enumerate(cats):
        p = prec[:, :, k]
        if (p > -1).any():
            per_class[c] = (float(p[0].mean()), float(p.mean()))
    return ev.stats[1], ev.stats[0], per_class


def test_map_equals_pycocotools_on_a_hand_made_case():
    report = evaluate_boxes(TRUTH, PREDS, IMAGES)
    ap50, ap, per_class = _pycocotools(TRUTH, PREDS, IMAGES)
    assert 0.0 < ap < ap50 < 1.0  # a case where the definition matters
    assert report["overall"]["mAP50"] == pytest.approx(ap50, abs=1e-12)
    assert report["overall"]["mAP50_95"] == pytest.approx(ap, abs=1e-12)
    rows = {r["class_id"]: r for r in report["per_class"]}
    assert set(per_class) == {1, 5}
    for c, (c50, c5095) in per_class.items():
        assert rows[c]["mAP50"] == pytest.approx(c50, abs=1e-12)
        assert rows[c]["mAP50_95"] == pytest.approx(c5095, abs=1e-12)
    assert rows[7]["mAP50"] is None and rows[7]["predictions"] == 1  # no ground truth: not in the mean


def test_map_equals_pycocotools_on_random_cases():
    rng = np.random.default_rng(0)
    for trial in range(5):
        images = [(f"f{i}", "CAM_FRONT") for i in range(4)]
        truth, preds = [], []
        for im in images:
            for _ in range(rng.integers(0, 6)):
                x, y, w, h = rng.uniform(0, 500), rng.uniform(0, 300), rng.uniform(5, 60), rng.uniform(5, 60)
                c = int(rng.integers(0, 3))
                truth.append(Box(im, c, (x, y, x + w, y + h)))
                if rng.random() < 0.8:  # a jittered detection, sometimes of another class
                    j = rng.normal(0, 0.15 * min(w, h), 4)
                    preds.append(
                        Box(
                            im,
                            c if rng.random() < 0.85 else (c + 1) % 3,
                            (x + j[0], y + j[1], x + w + j[2], y + h + j[3]),
                            float(rng.uniform(0.05, 1)),
                        )
                    )
            for _ in range(rng.integers(0, 3)):  # false positives
                x, y = rng.uniform(0, 500), rng.uniform(0, 300)
                preds.append(Box(im, int(rng.integers(0, 3)), (x, y, x + 20, y + 30), float(rng.uniform(0.05, 1))))
        if not truth:
            continue
        report = evaluate_boxes(truth, preds, images)
        ap50, ap, _ = _pycocotools(truth, preds, images)
        assert report["overall"]["mAP50"] == pytest.approx(ap50, abs=1e-12), trial
        assert report["overall"]["mAP50_95"] == pytest.approx(ap, abs=1e-12), trial


def test_best_f1_operating_point_and_det_t_by_hand():
    im = ("f0", "CAM_FRONT")
    truth = [Box(im, 2, (0, 0, 10, 10)), Box(im, 2, (100, 0, 110, 10))]
    preds = [Box(im, 2, (0, 0, 10, 10), 0.9), Box(im, 2, (50, 0, 60, 10), 0.8), Box(im, 2, (100, 0, 110, 10), 0.7)]
    report = evaluate_boxes(truth, preds, [im])
    green = report["per_class"][2]
    # cumulative (P, R): (1, .5), (.5, .5), (2/3, 1) -> best F1 0.8 at conf 0.7
    assert green["precision"] == pytest.approx(2 / 3) and green["recall"] == 1.0 and green["conf"] == 0.7
    assert green["f1"] == pytest.approx(0.8)
    # OpenLane-V2 11-point AP: precision 1 for recall thresholds 0..0.5 (6 points), 2/3 for 0.6..1 (5 points)
    assert green["olv2_ap"] == pytest.approx((6 + 5 * 2 / 3) / 11)
    # the 12 other attributes have neither ground truth nor predictions: 1 each
    assert report["overall"]["DET_t"] == pytest.approx((12 + (6 + 5 * 2 / 3) / 11) / 13)
    assert report["overall"]["precision"] == pytest.approx(2 / 3) and report["overall"]["recall"] == 1.0

    # OpenLane-V2 matches a prediction to its nearest ground truth only: IoU distance must be < 0.75
    far = [Box(im, 2, (0, 0, 10, 10), 0.9), Box(im, 2, (100, 0, 104, 10), 0.8)]  # IoU 0.4 -> distance 0.6: a match
    assert evaluate_boxes(truth, far, [im])["per_class"][2]["olv2_ap"] == pytest.approx(1.0)
    farther = [Box(im, 2, (0, 0, 10, 10), 0.9), Box(im, 2, (100, 0, 102, 10), 0.8)]  # IoU 0.2 -> 0.8: none
    assert evaluate_boxes(truth, farther, [im])["per_class"][2]["olv2_ap"] == pytest.approx(6 / 11)
    # predictions of an attribute without ground truth score 0 there
    wrong = evaluate_boxes([], [Box(im, 4, (0, 0, 10, 10), 0.9)], [im])
    assert wrong["per_class"][4]["olv2_ap"] == 0.0 and wrong["overall"]["DET_t"] == pytest.approx(12 / 13)


def test_eval_detect_cli_on_the_sample_truth(sample6, tmp_path):
    """The sample's truth as predictions (scores 1) with one frame missed and one error row."""
    truth = pq.read_table(sample6 / "truth.parquet").to_pylist()
    frames = sorted({t["frame_token"] for t in truth})
    missed, failed = frames[0], frames[1]
    rows = []
    for t in truth:
        if t["frame_token"] in (missed, failed):
            continue
        rows.append(
            {
                "frame_token": t["frame_token"],
                "camera": "CAM_FRONT",
                "x_min": t["x_min_px"],
                "y_min": t["y_min_px"],
                "x_max": t["x_max_px"],
                "y_max": t["y_max_px"],
                "class_id": t["class_id"],
                "score": 0.9,
            }
        )
    rows.append({"frame_token": missed, "camera": "CAM_FRONT", "x_min": None, "y_min": None, "x_max": None, "y_max": None})
    rows.append(
        {
            "frame_token": failed,
            "camera": "CAM_FRONT",
            "x_min": None,
            "y_min": None,
            "x_max": None,
            "y_max": None,
            "error": "CAM_FRONT image is missing [x.jpg]",
        }
    )
    preds = tmp_path / "preds.jsonl"
    preds.write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "report.json"
    proc = run_cli("eval-detect", preds, "--truth", sample6 / "truth.parquet", "--json", out, check=True)
    report = json.loads(out.read_text())
    n_all = len(truth)
    n_hit = sum(1 for t in truth if t["frame_token"] not in (missed, failed))
    o = report["overall"]
    assert o["gt"] == n_all and report["images_with_errors"] == 1
    assert o["recall"] == pytest.approx(n_hit / n_all) and o["precision"] == 1.0
    assert 0 < o["mAP50"] < 1 and o["mAP50"] == pytest.approx(o["mAP50_95"])  # exact boxes: AP equal at every IoU
    assert "DET_t" in proc.stdout and "mAP50" in proc.stdout and "all" in proc.stdout


def test_eval_detect_refuses_disjoint_frames(sample6, tmp_path):
    preds = tmp_path / "p.jsonl"
    preds.write_text(json.dumps({"frame_token": "nope", "x_min": None, "y_min": None, "x_max": None, "y_max": None}) + "\n")
    truth = tmp_path / "t.jsonl"
    truth.write_text(json.dumps({"frame_token": "other", "x_min": 1, "y_min": 1, "x_max": 5, "y_max": 5, "class_id": 1}) + "\n")
    proc = run_cli("eval-detect", preds, "--truth", truth)
    assert proc.returncode == 3 and "no image of the predictions" in proc.stderr


@pytest.mark.parametrize("suffix", [".jsonl", ".json", ".parquet"])
def test_boxes_writer_round_trips_and_keeps_a_partial_file_on_failure(tmp_path, suffix):
    from te_label.stages.detect.boxes_file import BoxesWriter, read_rows

    rows = [
        {
            "frame_token": "a",
            "camera": "CAM_FRONT",
            "x_min": 1.0,
            "y_min": 2.0,
            "x_max": 5.0,
            "y_max": 9.0,
            "class_id": 3,
            "class_name": "yellow",
            "score": 0.5,
            "te_id": "CAM_FRONT:0",
            "error": None,
        },
        {
            "frame_token": "b",
            "camera": "CAM_FRONT",
            "x_min": None,
            "y_min": None,
            "x_max": None,
            "y_max": None,
            "class_id": None,
            "class_name": None,
            "score": None,
            "te_id": None,
            "error": "CAM_FRONT image is missing [b.jpg]",
        },
    ]
    path = tmp_path / f"boxes{suffix}"
    with BoxesWriter(path, row_group=1) as w:
        w.write(rows[:1])
        assert not path.exists() and w.partial.exists()  # the final name appears only when complete
        w.write(rows[1:])
    assert read_rows(path) == rows and not w.partial.exists()
    broken = tmp_path / f"broken{suffix}"
    with pytest.raises(RuntimeError):
        with BoxesWriter(broken) as w:
            w.write(rows)
            raise RuntimeError("stop")
    assert not broken.exists() and w.partial.exists()
