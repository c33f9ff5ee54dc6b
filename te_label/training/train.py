"""``te-label train-detector``: the reference TE detector recipe on Ultralytics.

The recipe is the one of the reference detector (trained on OpenLane-V2 front images), its parts
in order of measured benefit: mosaic and mixup but no colour (HSV) augmentation, which destroys the
light state, and no horizontal flip, which swaps turn_left/turn_right and slight_left/slight_right;
class-balanced resampling; a higher weight on the classification loss (telling turn_left,
no_left_turn and slight_left apart is the hard part); pseudo-labels for distant TEs the
annotators missed; multi-scale TTA at detection time.

1. Convert the annotations (OpenLane-V2 front camera, or the built-in sample) into an
   Ultralytics dataset with the 13 TE names (``te_label.training.dataset``), class-balanced by
   repeat factors (``unknown`` lights down-sampled, rare signs over-sampled; printed and saved).
2. Train with the recipe: mosaic and mixup on, no colour (HSV) augmentation (it destroys the
   light state), no horizontal flip (it swaps turn_left/turn_right, slight_left/slight_right), a
   higher classification loss gain (``cls``: telling turn_left, no_left_turn and slight_left
   apart is the hard part).
3. Optionally a pseudo-label round: the intermediate model labels the training images; its
   boxes above a high confidence that overlap no label (TEs the annotators missed) are merged
   into the labels, and training continues from the intermediate weights.
4. Write the weights, their model card ``model.json`` (the input size to detect at, what the model
   was trained on: read by ``te-label detect``) and ``train_report.json`` (every setting used, the
   factors, the counts).

The model is a yaml (random weights: ``yolo26n.yaml``, ``yolo11s.yaml``, ``yolov8n.yaml``) or a
weights file on disk; nothing is downloaded.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

from te_label.foundation.errors import ConfigError
from te_label.foundation.geometry.boxes import iou_matrix
from te_label.foundation.records.classes import TE_CLASSES
from te_label.training.dataset import (
    LabelledImage,
    RepeatConfig,
    build_yolo_dataset,
    from_openlanev2,
    from_sample,
    read_hard_negatives,
    read_label,
    split_items,
    write_label,
)

# Ultralytics arguments for a few CPU epochs on a small dataset (tests, demo): an optimiser step
# per batch (nbs = batch), no warm-up (Ultralytics' lasts >= 100 steps), AdamW at a rate
# that decays little, milder scale jitter, validation and checkpoints at the last epoch only.
# Explicit --set values win.
PRESETS: dict[str, dict[str, Any]] = {
    "cpu-tiny": {"optimizer": "AdamW", "lr0": 0.003, "lrf": 0.3, "warmup_epochs": 0, "scale": 0.25, "val": False, "save": False},
}
RECIPE_FIXED = {"hsv_h": 0.0, "hsv_s": 0.0, "hsv_v": 0.0, "fliplr": 0.0, "flipud": 0.0}
# options te-label sets itself (through its own flags), so --set may not name them
_OWN = {
    "data",
    "model",
    "epochs",
    "imgsz",
    "batch",
    "device",
    "workers",
    "mosaic",
    "mixup",
    "cls",
    "project",
    "name",
    "exist_ok",
    "seed",
    "resume",
}


@dataclass(frozen=True)
class TrainSettings:
    model: str = "yolo26n.yaml"
    epochs: int = 100
    imgsz: int = 1280
    batch: int = 16
    device: str = "cpu"
    workers: int = 4
    crop: Optional[int] = None  # train on windows of this size around the TEs, scaled by imgsz / crop
    background_crops: int = 1
    copy_paste: int = 0  # with crop: elements pasted (rescaled to 10-40 px) onto each background window
    hard_negatives: Optional[str] = None  # with crop: a boxes file of `te-label detect` on the training images
    hard_negative_conf: float = 0.25  # a detection this confident that overlaps no annotation is a hard negative
    hard_negatives_per_image: int = 4
    val_fraction: float = 0.2
    mosaic: float = 1.0
    mixup: float = 0.15
    cls: float = 1.0  # Ultralytics' default is 0.5
    repeat: RepeatConfig = field(default_factory=RepeatConfig)
    pseudo_epochs: int = 0  # > 0: a pseudo-label round of this many epochs after the first
    pseudo_conf: float = 0.8
    pseudo_iou: float = 0.3  # a prediction overlapping every label by less than this is a missed TE
    pseudo_max_side_px: Optional[float] = None  # only boxes this small (distant TEs); None: any size
    seed: int = 0
    preset: Optional[str] = None  # a named set of Ultralytics arguments (PRESETS)
    overrides: dict = field(default_factory=dict)  # further Ultralytics train arguments (--set key=value)

    def validate(self) -> "TrainSettings":
        if self.epochs < 1 or self.pseudo_epochs < 0:
            raise ConfigError(f"epochs must be >= 1 and pseudo_epochs >= 0, got {self.epochs}, {self.pseudo_epochs}")
        if self.copy_paste < 0 or (self.copy_paste and self.crop is None):
            raise ConfigError(f"copy_paste must be >= 0 and needs crop (windows), got {self.copy_paste} with crop {self.crop}")
        if self.hard_negatives is not None and self.crop is None:
            raise ConfigError("hard negatives need crop (windows): a whole training image already contains them")
        if self.imgsz < 32 or (self.crop is not None and self.crop < 32):
            raise ConfigError(f"imgsz and crop must be >= 32, got {self.imgsz}, {self.crop}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"val_fraction must lie in [0, 1), got {self.val_fraction}")
        if self.mosaic <= 0 or self.mixup <= 0:
            raise ConfigError(f"the recipe keeps mosaic and mixup on (> 0), got mosaic={self.mosaic}, mixup={self.mixup}")
        if self.preset is not None and self.preset not in PRESETS:
            raise ConfigError(f"unknown preset {self.preset!r} (known: {sorted(PRESETS)})")
        if not 0.0 < self.pseudo_conf < 1.0:
            raise ConfigError(f"pseudo_conf must lie in (0, 1), got {self.pseudo_conf}")
        bad = sorted(set(self.overrides) & (set(RECIPE_FIXED) | _OWN))
        if bad:
            raise ConfigError(
                f"--set cannot change {bad}: the recipe fixes {sorted(RECIPE_FIXED)} "
                f"and te-label's own options set {sorted(_OWN & set(bad)) or 'the rest'}"
            )
        return self


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    """``key=value`` strings as Ultralytics arguments (values parsed as YAML scalars)."""
    import yaml

    out = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise ConfigError(f"--set expects key=value, got {pair!r}")
        k, v = pair.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


def _train_args(s: TrainSettings, data_yaml: Path, project: Path, name: str, epochs: int) -> dict[str, Any]:
    args = {
        "data": str(data_yaml),
        "epochs": epochs,
        "imgsz": s.imgsz,
        "batch": s.batch,
        "device": s.device,
        "workers": s.workers,
        "mosaic": s.mosaic,
        "mixup": s.mixup,
        "cls": s.cls,
        **RECIPE_FIXED,
        "close_mosaic": min(10, epochs // 5),
        "project": str(project),
        "name": name,
        "exist_ok": True,
        "seed": s.seed,
        "plots": False,
        "verbose": False,
    }
    if s.preset:
        args.update(PRESETS[s.preset])
        if "nbs" not in s.overrides:
            args["nbs"] = s.batch
    args.update(s.overrides)
    return args


def _weights_of(trainer_dir: Path) -> Path:
    for name in ("best.pt", "last.pt"):
        p = trainer_dir / "weights" / name
        if p.is_file():
            return p
    raise ConfigError(f"training wrote no weights under {trainer_dir / 'weights'}")


def _metrics(model) -> dict:
    m = getattr(model, "metrics", None)
    d = getattr(m, "results_dict", None)
    return {k: float(v) for k, v in d.items()} if isinstance(d, dict) else {}


def pseudo_label(weights: Path, base: list[tuple[Path, Path, list[Path]]], s: TrainSettings, device: str) -> dict[str, int]:
    """Add the intermediate model's confident boxes that overlap no label to the label files.

    A prediction at or above ``pseudo_conf`` whose IoU with every label (any class) and with
    every box already added is below ``pseudo_iou`` is a TE the annotators missed; with
    ``pseudo_max_side_px`` only boxes that small (distant TEs) are taken. Returns the count
    added per class.
    """
    import numpy as np

    from te_label.stages.detect.yolo import YoloDetector, decode_image_file

    det = YoloDetector(str(weights), imgsz=s.imgsz, conf=s.pseudo_conf, device=device)
    added: Counter = Counter()
    for image_path, label_path, dups in base:
        im = decode_image_file(image_path)
        h, w = im.shape[:2]
        raw = det.detect_images([im])[0]
        if not len(raw):
            continue
        labels = read_label(label_path, w, h)
        taken = [b[1:] for b in labels]
        new = []
        for i in np.argsort(-raw.scores, kind="stable"):
            box = raw.xyxy[i]
            if s.pseudo_max_side_px is not None and max(box[2] - box[0], box[3] - box[1]) > s.pseudo_max_side_px:
                continue
            if taken and iou_matrix(box[None, :], np.array(taken, dtype=float)).max() >= s.pseudo_iou:
                continue
            taken.append(tuple(float(v) for v in box))
            new.append((int(raw.class_ids[i]), *(float(v) for v in box)))
        if new:
            for path in (label_path, *dups):
                write_label(path, [*labels, *new], w, h)
            for n in new:
                added[TE_CLASSES[n[0]].name] += 1
    if base:  # labels changed: Ultralytics' label cache must be rebuilt
        for cache in base[0][1].parent.parent.glob("*.cache"):
            cache.unlink()
    return dict(added)


def detect_imgsz(imgsz: int, crop: Optional[int], image_width_px: Optional[int]) -> int:
    """The input size at which a model sees TEs as in training (a multiple of 32).

    Trained on whole images, that is the training size; trained on ``crop`` px windows scaled
    to ``imgsz``, TEs were seen at ``imgsz / crop`` of their pixel size, so whole images of width
    ``W`` are detected at ``W * imgsz / crop``.
    """
    from te_label.stages.detect.yolo import scaled_imgsz

    if crop is None or not image_width_px:
        return scaled_imgsz(imgsz, 1.0)
    return scaled_imgsz(image_width_px, imgsz / crop)


def model_card(report: dict, image_width_px: Optional[int], name: str) -> dict:
    """The card ``te-label detect`` reads beside the weights (from a ``train_report.json``)."""
    from te_label.stages.detect.yolo import CARD_KEY

    st = report["settings"]
    return {
        CARD_KEY: 1,
        "name": name,
        "detect_imgsz": detect_imgsz(st["imgsz"], st["crop"], image_width_px),
        "train_image_width_px": image_width_px,
        "te_scale": round(st["imgsz"] / st["crop"], 4) if st["crop"] else None,
        "trained_on": report["source"],
        "model": st["model"],
        "epochs": st["epochs"] + st["pseudo_epochs"],
        "recipe": report["recipe"],
        "te_label_version": report["te_label_version"],
        "ultralytics_version": report["ultralytics_version"],
    }


def image_width(path: str | Path) -> int:
    from PIL import Image

    with Image.open(path) as im:
        return int(im.size[0])


def train_detector(
    out_dir: str | Path,
    settings: TrainSettings,
    openlanev2: Optional[str | Path] = None,
    sample: Optional[str | Path] = None,
    camera: Optional[str] = None,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
) -> dict:
    """Convert, train (and pseudo-label), write ``out_dir/model.pt`` and ``out_dir/train_report.json``."""
    from te_label import __version__
    from te_label.stages.detect.offline import ultralytics_module
    from te_label.stages.detect.yolo import card_path, load_yolo, resolve_model, te_model_yaml

    s = settings.validate()
    if (openlanev2 is None) == (sample is None):
        raise ConfigError("give exactly one annotation source: --openlanev2 DIR or --sample DIR")
    # before the dataset is built (minutes on a large root): without Ultralytics nothing can be trained
    ultralytics_module("train-detector")
    t0 = time.perf_counter()
    out = Path(out_dir).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    items: list[LabelledImage] = (
        from_openlanev2(openlanev2, camera) if openlanev2 is not None else from_sample(sample, camera or "CAM_FRONT")
    )
    train, val = split_items(items, s.val_fraction)
    log(f"annotations: {len(items)} image(s), {sum(len(i.boxes) for i in items)} TE(s); train {len(train)}, held out {len(val)}")
    hard = None
    if s.hard_negatives is not None:
        hard = read_hard_negatives(s.hard_negatives, train, s.hard_negative_conf, s.hard_negatives_per_image)
        log(
            f"hard negatives: {hard.count} confident false detection(s) on {len(hard.boxes)} training image(s) "
            f"from {hard.path} ({hard.rows} detection(s); {hard.frames_unmatched} frame(s) not among the training images)"
        )
    ds = build_yolo_dataset(
        train,
        val,
        out / "dataset",
        crop=s.crop,
        repeat=s.repeat,
        seed=s.seed,
        background_crops=s.background_crops,
        log=log,
        copy_paste=s.copy_paste,
        hard_negatives=hard,
    )
    factors = {TE_CLASSES[c].name: round(f, 4) for c, f in ds.class_factors.items()}
    log("repeat factors (class-balanced resampling): " + ", ".join(f"{k} {v:g}" for k, v in factors.items()))
    log(f"training images: {ds.counts['train_images_before']} -> {ds.counts['train_images_after']} after resampling")
    (out / "repeat_factors.json").write_text(
        json.dumps({"factors": factors, "settings": asdict(s.repeat), **ds.counts}, indent=2) + "\n"
    )

    ref = resolve_model(s.model)
    if ref.lower().endswith((".yaml", ".yml")):
        model_yaml = te_model_yaml(s.model, out)
        model = load_yolo(model_yaml)
        init = {"from": "yaml (random weights)", "yaml": str(model_yaml)}
    else:
        model = load_yolo(ref)
        init = {"from": "weights", "weights": ref}
    rounds = []
    args1 = _train_args(s, ds.data_yaml, out / "runs", "round1", s.epochs)
    scale = f" (windows of {s.crop} px: TEs at {args1['imgsz'] / s.crop:g}x)" if s.crop else ""
    log(f"training round 1: {s.epochs} epoch(s) at {args1['imgsz']} px{scale}")
    model.train(**args1)
    w1 = _weights_of(out / "runs" / "round1")
    rounds.append({"name": "round1", "epochs": s.epochs, "weights": str(w1), "metrics": _metrics(model), "args": args1})
    final = w1
    pseudo = {"enabled": s.pseudo_epochs > 0, "conf": s.pseudo_conf, "iou": s.pseudo_iou, "max_side_px": s.pseudo_max_side_px}
    if s.pseudo_epochs > 0:
        added = pseudo_label(w1, ds.train_base, s, str(args1["device"]))
        pseudo.update({"added": added, "added_total": int(sum(added.values()))})
        log(f"pseudo-labels: {pseudo['added_total']} box(es) added above conf {s.pseudo_conf} " + json.dumps(added))
        model = load_yolo(w1)
        args2 = _train_args(s, ds.data_yaml, out / "runs", "round2", s.pseudo_epochs)
        log(f"training round 2 (with pseudo-labels): {s.pseudo_epochs} epoch(s)")
        model.train(**args2)
        final = _weights_of(out / "runs" / "round2")
        rounds.append(
            {"name": "round2", "epochs": s.pseudo_epochs, "weights": str(final), "metrics": _metrics(model), "args": args2}
        )
    weights = out / "model.pt"
    shutil.copyfile(final, weights)
    import ultralytics

    report = {
        "te_label_version": __version__,
        "ultralytics_version": ultralytics.__version__,
        "source": {
            "openlanev2": str(openlanev2) if openlanev2 else None,
            "sample": str(sample) if sample else None,
            "camera": camera,
        },
        "model": s.model,
        "init": init,
        "weights": str(weights),
        "recipe": {
            "mosaic": s.mosaic,
            "mixup": s.mixup,
            **RECIPE_FIXED,
            "cls": s.cls,
            "class_balanced_resampling": s.repeat.enabled,
            "pseudo_label_round": s.pseudo_epochs > 0,
        },
        "settings": {**asdict(s), "repeat": asdict(s.repeat)},
        "dataset": {
            "root": str(ds.root),
            "data_yaml": str(ds.data_yaml),
            "crop": s.crop,
            "skipped": ds.skipped,
            "hard_negative_windows": len(ds.hard_windows),
            **ds.counts,
        },
        "hard_negatives": None
        if hard is None
        else {
            "file": hard.path,
            "conf": s.hard_negative_conf,
            "per_image": s.hard_negatives_per_image,
            "found": hard.count,
            "images": len(hard.boxes),
            "windows": len(ds.hard_windows),
        },
        "repeat_factors": factors,
        "pseudo_labels": pseudo,
        "rounds": rounds,
        "elapsed_s": round(time.perf_counter() - t0, 2),
    }
    (out / "train_report.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    card = model_card(report, image_width(train[0].image_path) if train else None, name=out.name)
    card_path(weights).write_text(json.dumps(card, indent=2) + "\n")
    log(
        f"weights: {weights}; card: {card_path(weights)} (detect at imgsz {card['detect_imgsz']}); report: {out / 'train_report.json'}"
    )
    return report
