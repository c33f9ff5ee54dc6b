"""Rebuild the detector shipped with te-label (``--model te-label-sample``), and measure it.

    .venv/bin/python scripts/build_sample_detector.py [--work DIR] [--epochs 30] [--finetune-epochs 30]
        [--style random] [--copy-paste 2] [--init WEIGHTS [--hard-negatives]] [--install]
    .venv/bin/python scripts/build_sample_detector.py --measure WEIGHTS [--work DIR] [--update-card]   # measure only

1. generate a training sample (seed 11, 160 frames, 16 scenes: a world no test or demo uses) in
   ``--style`` (``random``: domain randomisation; ``default``: the fixed look);
2. ``te-label train-detector`` on it: yolo26n from random weights (or ``--init`` weights), the
   recipe, 128 px windows around the TEs at native scale (``--crop 128 --imgsz 128``),
   ``--copy-paste``, ``--preset cpu-tiny``; then a second ``train-detector`` from those weights,
   same recipe (a warm restart of the schedule); with ``--hard-negatives``, the ``--init`` weights
   first detect on the training sample and every confident detection that overlaps no annotation
   gets a window of its own in the training set, never pasted on (hard-negative mining);
3. measure (``te-label detect`` at the card's input size, ``te-label eval-detect``) on
   - the in-style held-out sample (seed 21, 80 frames in 8 scenes, default style: another world),
   - the held-out style (seed 21, 80 frames, ``--style holdout``: a look training never drew),
   once at one scale and once with the recipe's multi-scale TTA (0.7, 1.0, 1.4), every detection
   down to score 0.001 kept (average precision is the area under the whole precision-recall curve,
   as Ultralytics' val and the OpenLane-V2 devkit compute it: a score floor of 0.25 cuts the curve
   and lowers AP); and choose per-class thresholds for precision 0.95 on a validation sample (seed 31, 80
   frames, the training style) with ``te-label calibrate-detect``, then report precision and
   recall at those thresholds on both held-out sets;
4. with ``--install``: copy the weights to ``te_label/stages/detect/weights/te-yolo26n-sample.pt`` and
   write its card (``te-yolo26n-sample.json``: input size, training data, thresholds, the figures).

A step whose output is already in ``--work`` is not redone (so a finished training can be
measured and installed again). About 25 minutes on 2 CPU cores per 30 epochs.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
TRAIN_SEED, TRAIN_FRAMES = 11, 160
# 8 scenes of 10 frames: with 2 scenes (20 frames) a class's AP was one or two physical signs seen in a few frames
HELD_OUT_SEED, HELD_OUT_FRAMES = 21, 80
AP_CONF = 0.001  # the score floor of the detections average precision is computed on
TTA_SCALES = "0.7,1.0,1.4"  # the recipe's multi-scale test-time augmentation
# 8 scenes like the held-out sets: on 20 frames (2 scenes) one or two false detections moved a class's threshold far
VAL_SEED, VAL_FRAMES = 31, 80
TARGET_PRECISION = 0.95
# Hard negatives: detections down to this score that overlap no annotation (below detect's default
# 0.25: a look-alike the model half-believes is worth showing as background too)
HARD_NEGATIVE_CONF = 0.1
NAME = "te-label-sample"
NOTE = (
    "Trained only on te-label's generated sample (rendered scenes): it finds generated TEs and nothing else. "
    "Real data needs weights trained on OpenLane-V2 with te-label train-detector."
)


def te_label(*args: object) -> None:
    cmd = [str(Path(sys.executable).with_name("te-label")), *map(str, args)]
    print("+ " + " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


REALISM = "realistic"  # element sizes, occluders, box jitter as real data has them (te-label sample --realism)


def sample(path: Path, frames: int, seed: int, style: str) -> Path:
    if not (path / "truth.parquet").is_file():
        te_label("sample", path, "--frames", frames, "--seed", seed, "--style", style, "--realism", REALISM, "--overwrite")
    return path


def evaluate(weights: Path, data: Path, out: Path, *extra: object) -> dict:
    """eval-detect of ``weights`` on the sample ``data`` (detections kept in ``out``.jsonl)."""
    boxes = out.with_suffix(".jsonl")
    if not boxes.is_file():
        te_label("detect", "--dataroot", data / "nuscenes", "--model", weights, "--out", boxes, "--no-progress", *extra)
    report = out.with_suffix(".eval.json")
    te_label("eval-detect", boxes, "--truth", data / "truth.parquet", "--json", report, "--size-bins")
    return json.loads(report.read_text())


def figures(report: dict, seed: int, frames: int, style: str, imgsz: int, tta: str | None = None) -> dict:
    o = report["overall"]
    return {
        "sample_seed": seed,
        "frames": frames,
        "style": style,
        "imgsz": imgsz,
        "conf": AP_CONF,
        "tta_scales": tta,
        **{k: o[k] for k in ("gt", "mAP50", "mAP50_95", "precision", "recall", "DET_t") if k in o},
        "AP50_per_class": {r["class_name"]: r["mAP50"] for r in report["per_class"] if r["mAP50"] is not None},
        "recall_by_size": report.get("recall_by_size"),
    }


def at_thresholds(card_weights: Path, data: Path, out: Path) -> dict:
    """Precision and recall with ``--threshold card`` (the calibrated per-class thresholds)."""
    rep = evaluate(card_weights, data, out, "--threshold", "card")
    from te_label.consumers.evaluation.calibrate import _load, precision_recall

    truth, preds, images = _load(out.with_suffix(".jsonl"), data / "truth.parquet", None)
    pr = precision_recall(truth.boxes, preds.boxes, images)
    return {**pr, "mAP50": rep["overall"]["mAP50"]}


def measure(weights: Path, work: Path, card: dict, train_style: str) -> dict:
    from te_label.stages.detect.yolo import card_path

    imgsz = card["detect_imgsz"]
    in_style = sample(work / "held-out", HELD_OUT_FRAMES, HELD_OUT_SEED, "default")
    holdout = sample(work / "held-out-style", HELD_OUT_FRAMES, HELD_OUT_SEED, "holdout")
    val = sample(work / f"val-{train_style}", VAL_FRAMES, VAL_SEED, train_style)
    tag = weights.parent.name
    floor = ("--conf", AP_CONF)
    tta = (*floor, "--tta-scales", TTA_SCALES)
    a = evaluate(weights, in_style, work / f"{tag}-in-style", *floor)
    b = evaluate(weights, holdout, work / f"{tag}-holdout-style", *floor)
    a_tta = evaluate(weights, in_style, work / f"{tag}-in-style-tta", *tta)
    b_tta = evaluate(weights, holdout, work / f"{tag}-holdout-style-tta", *tta)
    # per-class thresholds on validation detections at a low floor, then P/R at them on the held-out sets
    vboxes = work / f"{tag}-val.jsonl"
    if not vboxes.is_file():
        te_label("detect", "--dataroot", val / "nuscenes", "--model", weights, "--out", vboxes, "--no-progress", "--conf", 0.05)
    calibrated = work / f"{tag}-calibrated" / "model.pt"
    calibrated.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(weights, calibrated)
    card_path(calibrated).write_text(json.dumps(card, indent=2) + "\n")
    te_label(
        "calibrate-detect",
        vboxes,
        "--truth",
        val / "truth.parquet",
        "--target-precision",
        TARGET_PRECISION,
        "--card",
        card_path(calibrated),
    )
    cal = json.loads(card_path(calibrated).read_text())
    return {
        "held_out": figures(a, HELD_OUT_SEED, HELD_OUT_FRAMES, "default", imgsz),
        "held_out_style": figures(b, HELD_OUT_SEED, HELD_OUT_FRAMES, "holdout", imgsz),
        "held_out_tta": figures(a_tta, HELD_OUT_SEED, HELD_OUT_FRAMES, "default", imgsz, TTA_SCALES),
        "held_out_style_tta": figures(b_tta, HELD_OUT_SEED, HELD_OUT_FRAMES, "holdout", imgsz, TTA_SCALES),
        "class_thresholds": cal["class_thresholds"],
        "class_thresholds_calibration": {
            **cal["class_thresholds_calibration"],
            "validation": {"sample_seed": VAL_SEED, "frames": VAL_FRAMES, "style": train_style},
            "held_out_at_thresholds": at_thresholds(calibrated, in_style, work / f"{tag}-in-style-card"),
            "held_out_style_at_thresholds": at_thresholds(calibrated, holdout, work / f"{tag}-holdout-style-card"),
        },
    }


def rebuild_command(a: argparse.Namespace) -> str:
    """The command that rebuilds these weights, without this machine's paths (--init names the previous weights)."""
    cmd = ["python scripts/build_sample_detector.py"]
    if a.init:
        cmd.append("--init PREVIOUS_BUILTIN.pt")
    cmd += [f"--train-frames {a.train_frames}", f"--epochs {a.epochs}", f"--finetune-epochs {a.finetune_epochs}"]
    cmd += [f"--style {a.style}", f"--copy-paste {a.copy_paste}"]
    cmd += ["--hard-negatives"] if a.hard_negatives else []
    cmd += ["--install"]
    return " ".join(cmd)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--finetune-epochs", type=int, default=30, help="second round from the first weights (0: none)")
    ap.add_argument("--style", default="random", choices=("random", "default"), help="look of the training sample")
    ap.add_argument("--copy-paste", type=int, default=2, help="elements pasted onto each background window")
    ap.add_argument("--train-frames", type=int, default=TRAIN_FRAMES, help="frames of the training sample (10 a scene)")
    ap.add_argument(
        "--init-label", default=None, help="how the card names the --init weights (default: their path on this machine)"
    )
    ap.add_argument("--init", type=Path, default=None, help="start round 1 from these weights instead of yolo26n.yaml")
    ap.add_argument(
        "--hard-negatives",
        action="store_true",
        help="with --init: detect with those weights on the training sample first, and train with a window on each "
        "confident false detection (train-detector --hard-negatives)",
    )
    ap.add_argument("--measure", type=Path, default=None, help="only measure these weights (with their card)")
    ap.add_argument(
        "--update-card", action="store_true", help="with --measure: write the figures and thresholds into the weights' card"
    )
    ap.add_argument("--install", action="store_true", help="copy the weights and card into te_label/stages/detect/weights/")
    a = ap.parse_args()

    from te_label.stages.detect.yolo import BUILTIN_MODELS, builtin_model_path, card_path, read_model_card
    from te_label.training.train import image_width, model_card

    work = (a.work or Path(tempfile.mkdtemp(prefix="te-sample-detector-"))).resolve()
    if a.measure is not None:
        weights = a.measure.resolve()
        card = read_model_card(weights)
        train_style = card.get("trained_on", {}).get("style", "default")
        m = measure(weights, work, card, train_style)
        print(json.dumps({k: v for k, v in m.items() if k != "class_thresholds"}, indent=2))
        (work / f"{weights.parent.name}-measure.json").write_text(json.dumps(m, indent=2) + "\n")
        if a.update_card:
            card.update(m)
            card_path(weights).write_text(json.dumps(card, indent=2) + "\n")
            print(f"updated {card_path(weights)}")
        return 0

    train, det = work / "train", work / "det"
    sample(train, a.train_frames, TRAIN_SEED, a.style)
    recipe = [
        "--crop",
        128,
        "--imgsz",
        128,
        "--batch",
        16,
        "--background-crops",
        3,
        "--copy-paste",
        a.copy_paste,
        "--val-fraction",
        0,
        "--mixup",
        0.1,
        "--workers",
        0,
        "--preset",
        "cpu-tiny",
        "--seed",
        0,
    ]
    start = a.init.resolve() if a.init else "yolo26n.yaml"
    if a.hard_negatives:
        if a.init is None:
            ap.error("--hard-negatives mines with the --init weights: give --init")
        mined = work / "train-detections.jsonl"
        if not mined.is_file():
            te_label(
                "detect", "--dataroot", train / "nuscenes", "--model", start, "--out", mined, "--no-progress",
                "--conf", HARD_NEGATIVE_CONF,
            )  # fmt: skip
        recipe += ["--hard-negatives", mined, "--hard-negative-conf", HARD_NEGATIVE_CONF]
    if not (det / "model.pt").is_file():
        te_label("train-detector", "--sample", train, "--out", det, "--model", start, "--epochs", a.epochs, *recipe)
    epochs = a.epochs
    if a.finetune_epochs > 0:
        first, det = det, work / "det-finetuned"
        if not (det / "model.pt").is_file():
            te_label(
                "train-detector",
                "--sample",
                train,
                "--out",
                det,
                "--model",
                first / "model.pt",
                "--epochs",
                a.finetune_epochs,
                *recipe,
            )
        epochs += a.finetune_epochs
    report = json.loads((det / "train_report.json").read_text())
    first_image = sorted((train / "nuscenes" / "samples" / "CAM_FRONT").glob("*.jpg"))[0]
    card = model_card(report, image_width(first_image), name=NAME)
    card["epochs"] = epochs
    card["model"] = "yolo26n.yaml"  # the architecture, whatever round the weights come from
    card.update(
        {
            "note": NOTE,
            "trained_on": {
                "sample_seed": TRAIN_SEED,
                "frames": a.train_frames,
                "generator": "te-label sample",
                "style": a.style,
                "realism": REALISM,
            },
            "rounds": {
                "from_yaml_epochs": a.epochs,
                "finetune_epochs": a.finetune_epochs,
                "init": a.init_label or (str(a.init) if a.init else None),
            },
            "copy_paste": a.copy_paste,
            "hard_negatives": report.get("hard_negatives")
            and {k: report["hard_negatives"][k] for k in ("conf", "per_image", "found", "images", "windows")},
            "rebuild": rebuild_command(a),
        }
    )
    card_path(det / "model.pt").write_text(json.dumps(card, indent=2) + "\n")
    card.update(measure(det / "model.pt", work, card, a.style))
    card_path(det / "model.pt").write_text(json.dumps(card, indent=2) + "\n")
    print(json.dumps({k: card[k] for k in ("held_out", "held_out_style")}, indent=2))
    if a.install:
        target = builtin_model_path(NAME)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(det / "model.pt", target)
        card_path(target).write_text(json.dumps(card, indent=2) + "\n")
        print(f"installed {BUILTIN_MODELS[NAME]} ({target.stat().st_size / 1e6:.1f} MB) and its card in {target.parent}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
