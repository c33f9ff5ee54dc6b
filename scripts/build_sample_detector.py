"""Rebuild the detector shipped with te-label (``--model te-label-sample``), and measure it.

    .venv/bin/python scripts/build_sample_detector.py [--work DIR] [--epochs 30] [--finetune-epochs 30] [--install]

1. generate a training sample (seed 11, 160 frames, 16 scenes: a world no test or demo uses);
2. ``te-label train-detector`` on it: yolo26n from random weights, the recipe, 128 px windows
   around the TEs at native scale (``--crop 128 --imgsz 128``), ``--preset cpu-tiny``; then a
   second ``train-detector`` from those weights, same recipe (a warm restart of the schedule);
3. generate a held-out sample (seed 21, 20 frames: another world), ``te-label detect`` on it at
   the card's input size and ``te-label eval-detect`` against its truth;
4. with ``--install``: copy the weights to ``te_label/stages/detect/weights/te-yolo26n-sample.pt`` and
   write its card (``te-yolo26n-sample.json``: input size, training data, the held-out metrics).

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
HELD_OUT_SEED, HELD_OUT_FRAMES = 21, 20
NAME = "te-label-sample"
NOTE = (
    "Trained only on te-label's generated sample (rendered scenes): it finds generated TEs and nothing else. "
    "Real data needs weights trained on OpenLane-V2 with te-label train-detector."
)


def te_label(*args: object) -> None:
    cmd = [str(Path(sys.executable).with_name("te-label")), *map(str, args)]
    print("+ " + " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--finetune-epochs", type=int, default=30, help="second round from the first weights (0: none)")
    ap.add_argument("--install", action="store_true", help="copy the weights and card into te_label/stages/detect/weights/")
    a = ap.parse_args()

    from te_label.stages.detect.yolo import BUILTIN_MODELS, builtin_model_path, card_path
    from te_label.training.train import image_width, model_card

    work = (a.work or Path(tempfile.mkdtemp(prefix="te-sample-detector-"))).resolve()
    train, held, det = work / "train", work / "held-out", work / "det"
    if not (train / "truth.parquet").is_file():
        te_label("sample", train, "--frames", TRAIN_FRAMES, "--seed", TRAIN_SEED, "--overwrite")
    recipe = [
        "--crop",
        128,
        "--imgsz",
        128,
        "--batch",
        16,
        "--background-crops",
        3,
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
    if not (det / "model.pt").is_file():
        te_label("train-detector", "--sample", train, "--out", det, "--model", "yolo26n.yaml", "--epochs", a.epochs, *recipe)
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
    if not (held / "truth.parquet").is_file():
        te_label("sample", held, "--frames", HELD_OUT_FRAMES, "--seed", HELD_OUT_SEED, "--overwrite")
    report = json.loads((det / "train_report.json").read_text())
    first_image = sorted((train / "nuscenes" / "samples" / "CAM_FRONT").glob("*.jpg"))[0]
    card = model_card(report, image_width(first_image), name=NAME)
    card["epochs"] = epochs
    card["model"] = "yolo26n.yaml"  # the architecture (random weights), whatever round the weights come from
    card_path(det / "model.pt").write_text(json.dumps(card, indent=2) + "\n")
    boxes = work / "held-out-boxes.jsonl"
    te_label("detect", "--dataroot", held / "nuscenes", "--model", det / "model.pt", "--out", boxes, "--no-progress")
    te_label("eval-detect", boxes, "--truth", held / "truth.parquet", "--json", work / "held-out-eval.json")
    overall = json.loads((work / "held-out-eval.json").read_text())["overall"]
    card.update(
        {
            "note": NOTE,
            "trained_on": {"sample_seed": TRAIN_SEED, "frames": TRAIN_FRAMES, "generator": "te-label sample"},
            "rounds": {"from_yaml_epochs": a.epochs, "finetune_epochs": a.finetune_epochs},
            "held_out": {
                "sample_seed": HELD_OUT_SEED,
                "frames": HELD_OUT_FRAMES,
                "imgsz": card["detect_imgsz"],
                "conf": 0.25,
                **{k: overall[k] for k in ("gt", "mAP50", "mAP50_95", "precision", "recall", "DET_t") if k in overall},
            },
            "rebuild": "python scripts/build_sample_detector.py --install",
        }
    )
    print(json.dumps(card["held_out"], indent=2))
    if a.install:
        target = builtin_model_path(NAME)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(det / "model.pt", target)
        card_path(target).write_text(json.dumps(card, indent=2) + "\n")
        print(f"installed {BUILTIN_MODELS[NAME]} ({target.stat().st_size / 1e6:.1f} MB) and its card in {target.parent}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
