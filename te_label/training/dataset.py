"""TE annotations -> an Ultralytics detection dataset (images, YOLO label files, data yaml).

Sources: OpenLane-V2 per-frame info JSON (subset_A or subset_B layout,
``{split}/{segment}/info/{timestamp}.json`` with the front image at
``{split}/{segment}/image/{camera}/{timestamp}.jpg``) or the built-in sample (its
``truth.parquet`` joined to its nuScenes dataroot, so frames without an OpenLane-V2 file count
too). Class ids are the OpenLane-V2 attributes, 0-12, so the data yaml lists the 13 TE names in
that order and a trained model maps back by name.

The held-out split follows the source's own ``val`` split when it has one, else whole
segments/scenes are held out (never frames of a scene seen in training).

Class balance (``unknown`` lights are about half of all labels and carry no planning information,
so they are down-sampled; rare signs are over-sampled) is by repeat factors, per image: ``r_c = clip(sqrt(t / f_c),
1, max_repeat)`` for a class present in a fraction ``f_c`` of the labelled training images, a
fixed factor below 1 for ``unknown`` lights, and ``r_image = max_c r_c`` over its classes. The
image is written ``floor(r) + [u < frac(r)]`` times (``u`` seeded), so an image of only
``unknown`` lights is kept with probability ``r_unknown``.
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional, Sequence

import numpy as np

from te_label.foundation.errors import ConfigError, DatasetError
from te_label.foundation.geometry.boxes import iou_matrix
from te_label.foundation.records.classes import NUM_CLASSES, TE_CLASSES, te_class
from te_label.io.datasets.nuscenes import NuScenesAdapter
from te_label.training.copy_paste import ElementPool

FRONT_CAMERAS = ("CAM_FRONT", "ring_front_center")  # subset_B, subset_A


@dataclass(frozen=True)
class LabelledImage:
    """One annotated front image: boxes are ``(class_id, x_min, y_min, x_max, y_max)`` in pixels."""

    key: str  # unique, file-name safe
    image_path: Path
    group: str  # segment / scene: the unit of the held-out split
    boxes: tuple[tuple[int, float, float, float, float], ...]
    split: Optional[str] = None  # the source's own split ("train", "val"), if any
    source: str = ""  # the annotation file (for error messages)
    frame_token: str = ""  # the frame's token in its dataset adapter (joins a boxes file of `te-label detect`)


# --- sources ---------------------------------------------------------------------------------


def _front_camera(info: dict, camera: Optional[str], path: Path) -> str:
    sensors = info.get("sensor") or {}
    if camera:
        return camera
    for cam in FRONT_CAMERAS:
        if cam in sensors:
            return cam
    raise DatasetError(
        f"OpenLane-V2 info file {path}: no front camera among {list(FRONT_CAMERAS)} in 'sensor' (has {sorted(sensors)})"
    )


def _olv2_image(root: Path, info_path: Path, info: dict, camera: str, timestamp: int) -> Path:
    seg_dir = info_path.parent.parent
    candidates = [seg_dir / "image" / camera / f"{timestamp}.jpg"]
    rel = ((info.get("sensor") or {}).get(camera) or {}).get("image_path")
    if rel:
        candidates += [root / rel, root.parent / rel]
    for c in candidates:
        if c.is_file():
            return c
    return candidates[0]


def from_openlanev2(root: str | Path, camera: Optional[str] = None) -> list[LabelledImage]:
    """Every annotated OpenLane-V2 frame under ``root`` with its front image and TE boxes.

    Frames are those of the adapter (``te_label.io.datasets.openlanev2_files``): a ``<timestamp>-ls.json``
    (Map Element Bucket) is the same frame as its ``<timestamp>.json`` and is read only where that
    file is absent; an info file without ``annotation`` (the test split) is left out.
    """
    from te_label.io.datasets.openlanev2_files import annotation_of, info_files

    root = Path(root).expanduser().resolve()
    if not root.is_dir():
        raise DatasetError(f"OpenLane-V2 folder does not exist: {root}")
    out = []
    for f in info_files(root):
        path = f.path
        try:
            info = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise DatasetError(f"OpenLane-V2 info file {path} cannot be read: {exc}") from None
        if not isinstance(info, dict):
            raise DatasetError(f"OpenLane-V2 info file {path} is not a JSON object")
        annotation = annotation_of(info, path)
        if annotation is None:
            continue  # not annotated
        cam = _front_camera(info, camera, path)
        boxes = []
        for i, te in enumerate((annotation if isinstance(annotation, dict) else {}).get("traffic_element") or []):
            try:
                (x1, y1), (x2, y2) = te["points"]
                cls = te_class(te["attribute"]).class_id
            except Exception as exc:  # noqa: BLE001 - any malformed element is named
                raise DatasetError(
                    f"OpenLane-V2 info file {path}: traffic_element {i} (id {te.get('id')!r}) is malformed: {exc}"
                ) from None
            boxes.append((cls, float(min(x1, x2)), float(min(y1, y2)), float(max(x1, x2)), float(max(y1, y2))))
        segment = str(info.get("segment_id") or f.segment)
        split = f.split
        out.append(
            LabelledImage(
                f"{segment}_{f.timestamp}",
                _olv2_image(root, path, info, cam, f.timestamp),
                segment,
                tuple(boxes),
                split,
                str(path),
                f"{f.split}/{f.segment}/{f.timestamp}",  # the OpenLane-V2 adapter's frame token
            )
        )
    if not out:
        raise DatasetError(f"no annotated OpenLane-V2 info files (<split>/<segment>/info/<timestamp>.json) under {root}")
    return out


def from_sample(sample_dir: str | Path, camera: str = "CAM_FRONT") -> list[LabelledImage]:
    """The built-in sample: every frame of its nuScenes dataroot, boxes from its truth.parquet."""
    import pyarrow.parquet as pq

    sample_dir = Path(sample_dir).expanduser().resolve()
    truth_path = sample_dir / "truth.parquet"
    if not truth_path.is_file() or not (sample_dir / "nuscenes").is_dir():
        raise DatasetError(f"{sample_dir} is not a te-label sample (needs truth.parquet and nuscenes/)")
    by_frame: dict[str, list] = {}
    for row in pq.read_table(truth_path).to_pylist():
        if row.get("camera", camera) != camera:
            continue
        by_frame.setdefault(row["frame_token"], []).append(
            (int(row["class_id"]), float(row["x_min_px"]), float(row["y_min_px"]), float(row["x_max_px"]), float(row["y_max_px"]))
        )
    adapter = NuScenesAdapter(sample_dir / "nuscenes", cameras=(camera,))
    out = []
    for key in adapter.frame_keys():
        view = adapter.load_frame(key).camera(camera)
        out.append(
            LabelledImage(
                key.frame_token,
                view.image_path,
                key.scene_token,
                tuple(by_frame.get(key.frame_token, ())),
                None,
                str(truth_path),
                key.frame_token,
            )
        )
    return out


def split_items(items: Sequence[LabelledImage], val_fraction: float) -> tuple[list[LabelledImage], list[LabelledImage]]:
    """(train, val): the source's ``val`` split when present, else the last whole groups."""
    if any(it.split == "val" for it in items) and any(it.split == "train" for it in items):
        return [it for it in items if it.split == "train"], [it for it in items if it.split == "val"]
    groups = sorted({it.group for it in items})
    if val_fraction <= 0 or len(groups) < 2:
        if val_fraction > 0:
            raise ConfigError(
                f"a held-out split needs at least two segments/scenes; the source has {len(groups)} (use --val-fraction 0)"
            )
        return list(items), []
    n_val = min(len(groups) - 1, max(1, round(val_fraction * len(groups))))
    val_groups = set(groups[-n_val:])
    return [it for it in items if it.group not in val_groups], [it for it in items if it.group in val_groups]


# --- repeat factors --------------------------------------------------------------------------


@dataclass(frozen=True)
class RepeatConfig:
    threshold: float = 0.3  # t: classes in fewer than this fraction of images are repeated
    max_repeat: float = 4.0
    unknown_factor: float = 0.5  # `unknown` lights carry no planning information (about half of real labels)
    enabled: bool = True


def class_repeat_factors(items: Sequence[LabelledImage], cfg: RepeatConfig) -> dict[int, float]:
    labelled = [it for it in items if it.boxes]
    factors = {}
    for c in TE_CLASSES:
        if c.name == "unknown":
            factors[c.class_id] = cfg.unknown_factor
            continue
        n = sum(1 for it in labelled if any(b[0] == c.class_id for b in it.boxes))
        if n == 0:
            factors[c.class_id] = 1.0
            continue
        f = n / len(labelled)
        factors[c.class_id] = float(min(cfg.max_repeat, max(1.0, math.sqrt(cfg.threshold / f))))
    return factors


def image_repeat(item: LabelledImage, factors: dict[int, float]) -> float:
    if not item.boxes:
        return 1.0
    return max(factors[b[0]] for b in item.boxes)


def repeat_counts(items: Sequence[LabelledImage], factors: dict[int, float], seed: int) -> list[int]:
    rng = random.Random(seed)
    counts = []
    for it in items:
        r = image_repeat(it, factors)
        counts.append(int(math.floor(r)) + (1 if rng.random() < r - math.floor(r) else 0))
    return counts


# --- hard negatives --------------------------------------------------------------------------

XYXY = tuple[float, float, float, float]


@dataclass(frozen=True)
class HardNegatives:
    """Confident false detections per training image (``LabelledImage.key`` -> boxes), and where they came from."""

    boxes: dict[str, tuple[XYXY, ...]]
    path: str
    rows: int  # detections in the file
    frames_matched: int  # its frames that are training images
    frames_unmatched: int  # its frames that are not (another dataset, or held-out frames)

    @property
    def count(self) -> int:
        return sum(len(b) for b in self.boxes.values())


def read_hard_negatives(
    path: str | Path,
    items: Sequence[LabelledImage],
    min_score: float = 0.25,
    per_image: int = 4,
    max_iou: float = 0.1,
) -> HardNegatives:
    """The hard negatives in a boxes file of ``te-label detect`` run on the training images.

    A detection is a hard negative when it scores at least ``min_score`` and overlaps every
    annotated box of its image by less than ``max_iou`` (any class: a misclassified element is not
    background); per image the ``per_image`` best-scoring ones are kept. Rows join the images by
    their ``frame_token`` (the token the dataset adapter gives the frame, which ``detect`` writes);
    the file is read as ``eval-detect`` reads predictions (error rows and rows without a box are
    frames, not detections), and a box with a non-finite corner is skipped.
    Hard-negative mining is the usual cure for confident false positives on look-alikes (dark
    windows, cabinets, the backs of signs): random background windows seldom land on them.
    """
    from te_label.consumers.evaluation.detect import read_boxes_file

    if not 0.0 <= min_score <= 1.0 or per_image < 1 or not 0.0 <= max_iou < 1.0:
        raise ConfigError(
            f"hard negatives need min_score in [0, 1], per_image >= 1 and max_iou in [0, 1), got {min_score}, {per_image}, {max_iou}"
        )
    path = Path(path).expanduser().resolve()
    by_token = {it.frame_token or it.key: it for it in items}
    found: dict[str, list[tuple[float, XYXY]]] = {}
    rows, matched, unmatched = 0, set(), set()
    for det in read_boxes_file(path).boxes:
        if not all(math.isfinite(v) for v in det.xyxy):
            continue  # a NaN corner (pandas' missing value): no box
        rows += 1
        token = det.image[0]
        item = by_token.get(token)
        if item is None:
            unmatched.add(token)
            continue
        matched.add(token)
        box = det.xyxy
        if det.score < min_score or box[2] <= box[0] or box[3] <= box[1]:
            continue
        if item.boxes and iou_matrix(np.asarray([box]), np.asarray([b[1:] for b in item.boxes])).max() >= max_iou:
            continue
        found.setdefault(item.key, []).append((det.score, box))
    if rows and not matched:
        raise DatasetError(
            f"hard-negatives boxes file {path}: none of its {len(unmatched)} frame(s) is a training image "
            "(run te-label detect on the training data itself)"
        )
    boxes = {k: tuple(b for _, b in sorted(v, key=lambda sb: -sb[0])[:per_image]) for k, v in found.items()}
    return HardNegatives(boxes, str(path), rows, len(matched), len(unmatched))


# --- writing ---------------------------------------------------------------------------------


@dataclass
class YoloDataset:
    root: Path
    data_yaml: Path
    train_base: list[tuple[Path, Path, list[Path]]] = field(default_factory=list)  # (image, label, duplicate labels)
    class_factors: dict[int, float] = field(default_factory=dict)
    counts: dict = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    pasted: int = 0  # elements pasted onto background windows (copy_paste)
    hard_windows: list[str] = field(default_factory=list)  # keys of the windows placed on hard negatives


def _label_lines(boxes: Iterable[tuple], width: int, height: int) -> list[str]:
    lines = []
    for cls, x1, y1, x2, y2 in boxes:
        x1, x2 = max(0.0, x1), min(float(width), x2)
        y1, y2 = max(0.0, y1), min(float(height), y2)
        if x2 - x1 < 1 or y2 - y1 < 1:
            continue
        cx, cy = (x1 + x2) / 2 / width, (y1 + y2) / 2 / height
        lines.append(f"{int(cls)} {cx:.6f} {cy:.6f} {(x2 - x1) / width:.6f} {(y2 - y1) / height:.6f}")
    return lines


def write_label(path: Path, boxes: Iterable[tuple], width: int, height: int) -> None:
    lines = _label_lines(boxes, width, height)
    path.write_text("\n".join(lines) + ("\n" if lines else ""))


def read_label(path: Path, width: int, height: int) -> list[tuple[int, float, float, float, float]]:
    out = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        c, cx, cy, w, h = line.split()
        cx, cy, w, h = float(cx) * width, float(cy) * height, float(w) * width, float(h) * height
        out.append((int(c), cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2))
    return out


def _link(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def _crops(
    item: LabelledImage,
    size: int,
    rng: random.Random,
    backgrounds: int,
    min_visible: float,
    hard: Sequence[tuple[float, float, float, float]] = (),
):
    """Windows of ``size`` px around each TE (random offset), around each hard negative in ``hard``
    (a confident false detection, ``(x_min, y_min, x_max, y_max)``), plus background windows.

    Yields ``(window, keep, hide, hard_window)``: boxes visible at least ``min_visible`` inside the
    window are clipped to it (``keep``); the part of a box visible less than that is painted over
    by the caller (``hide``: an unlabelled half-element would teach the model that it is
    background). ``hard_window``: the window was placed on a hard negative (copy-paste leaves it
    alone, so the model sees the look-alike as background).
    """
    from PIL import Image

    with Image.open(item.image_path) as im:
        width, height = im.size
    sw, sh = min(size, width), min(size, height)
    windows = []

    def place(lo: float, hi: float, size: int, limit: int, margin: float) -> int:
        # a window start in [hi + margin - size, lo - margin] (the box inside, away from the edges), within the image
        a, b = max(0, math.ceil(hi + margin) - size), min(int(lo - margin), limit - size)
        if a > b:  # the box (with margin) is larger than the window: center it
            return int(min(max(0, (lo + hi) / 2 - size / 2), limit - size))
        return rng.randint(a, b)

    for _, x1, y1, x2, y2 in item.boxes:
        # TEs cut by a window edge teach the model that edges are objects: keep them inside, with a margin
        m = max(4.0, 0.15 * max(x2 - x1, y2 - y1))
        if any(wx + m <= x1 and x2 + m <= wx + sw and wy + m <= y1 and y2 + m <= wy + sh for wx, wy in windows):
            continue  # already well inside an earlier window
        windows.append((place(x1, x2, sw, width, m), place(y1, y2, sh, height, m)))
    n_te_windows = len(windows)
    for x1, y1, x2, y2 in hard:
        m = max(4.0, 0.15 * max(x2 - x1, y2 - y1))
        if any(wx + m <= x1 and x2 + m <= wx + sw and wy + m <= y1 and y2 + m <= wy + sh for wx, wy in windows):
            continue  # already well inside a window: the model sees it there
        windows.append((place(x1, x2, sw, width, m), place(y1, y2, sh, height, m)))
    n_hard_end = len(windows)

    def touches_te(wx: int, wy: int) -> bool:
        return any(x1 < wx + sw and wx < x2 and y1 < wy + sh and wy < y2 for _, x1, y1, x2, y2 in item.boxes)

    for k in range(backgrounds):
        # pure background (no TE in the window) where one can be found: sky, facades, vehicles, road
        for _ in range(30):
            wx, wy = rng.randint(0, width - sw), rng.randint(0, height - sh)
            if k % 2 == 0:  # every other one on an image edge: at detection time the edges meet the letterbox padding
                edge = rng.randrange(4)
                wx, wy = (wx, 0) if edge == 0 else (wx, height - sh) if edge == 1 else (0, wy) if edge == 2 else (width - sw, wy)
            if not touches_te(wx, wy):
                break
        windows.append((wx, wy))
    for w, (wx, wy) in enumerate(windows):
        keep, hide = [], []
        for cls, x1, y1, x2, y2 in item.boxes:
            ix1, iy1, ix2, iy2 = max(x1, wx), max(y1, wy), min(x2, wx + sw), min(y2, wy + sh)
            inter = max(0.0, ix2 - ix1) * max(0.0, iy2 - iy1)
            area = max(1e-9, (x2 - x1) * (y2 - y1))
            if inter <= 0:
                continue
            shifted = (cls, ix1 - wx, iy1 - wy, ix2 - wx, iy2 - wy)
            (keep if inter / area >= min_visible else hide).append(shifted)
        yield (wx, wy, wx + sw, wy + sh), keep, hide, n_te_windows <= w < n_hard_end


def build_yolo_dataset(
    train: Sequence[LabelledImage],
    val: Sequence[LabelledImage],
    out_dir: str | Path,
    crop: Optional[int] = None,
    repeat: RepeatConfig = RepeatConfig(),
    seed: int = 0,
    background_crops: int = 1,
    min_visible: float = 0.9,
    log=print,
    copy_paste: int = 0,
    hard_negatives: Optional[HardNegatives] = None,
) -> YoloDataset:
    """Write ``out_dir/{images,labels}/{train,val}`` and ``out_dir/data.yaml``.

    ``crop``: write windows of ``crop`` px around the TEs (one per TE not already well inside an
    earlier window, and ``background_crops`` more per image, every other one on an image edge)
    instead of whole images: a small training input then sees the TEs at ``imgsz / crop`` of
    their pixel size, which detection reproduces with ``imgsz = image width * imgsz / crop``.
    ``copy_paste`` (with ``crop``): paste up to that many training elements, rescaled to 10-40
    px, onto each background window of the training split (``te_label.training.copy_paste``).
    ``hard_negatives`` (with ``crop``): a window more around each hard negative of a training
    image (``read_hard_negatives``), never pasted on.
    """
    from PIL import Image, ImageDraw, UnidentifiedImageError

    if hard_negatives is not None and crop is None:
        raise ConfigError("hard negatives need windows (crop): a whole image already contains them")

    root = Path(out_dir).expanduser().resolve()
    if root.exists():
        shutil.rmtree(root)
    ds = YoloDataset(root, root / "data.yaml")
    rng = random.Random(seed)
    pool = ElementPool(random.Random(seed + 1))

    def emit(items: Sequence[LabelledImage], split: str) -> list[LabelledImage]:
        img_dir, lbl_dir = root / "images" / split, root / "labels" / split
        img_dir.mkdir(parents=True)
        lbl_dir.mkdir(parents=True)
        written: list[LabelledImage] = []
        for it in items:
            if not it.image_path.is_file():
                ds.skipped.append(f"{it.source}: image {it.image_path} is missing")
                continue
            try:
                if crop is None:
                    with Image.open(it.image_path) as im:
                        w, h = im.size
                        im.verify()
                    img = img_dir / f"{it.key}{it.image_path.suffix.lower()}"
                    _link(it.image_path, img)
                    write_label(lbl_dir / f"{it.key}.txt", it.boxes, w, h)
                    written.append(LabelledImage(it.key, img, it.group, it.boxes, split, it.source))
                    continue
                with Image.open(it.image_path) as im:
                    full = im.convert("RGB")
                if copy_paste and split == "train":
                    pool.add_from(full, it.boxes)
                hard = hard_negatives.boxes.get(it.key, ()) if hard_negatives is not None and split == "train" else ()
                for j, (window, keep, hide, hard_window) in enumerate(_crops(it, crop, rng, background_crops, min_visible, hard)):
                    tile = full.crop(window)
                    if hide:
                        draw = ImageDraw.Draw(tile)
                        fill = tuple(int(v) for v in tile.resize((1, 1)).getpixel((0, 0)))
                        for _, x1, y1, x2, y2 in hide:
                            draw.rectangle([x1 - 1, y1 - 1, x2 + 1, y2 + 1], fill=fill)
                    if copy_paste and split == "train" and not keep and not hard_window:
                        keep = pool.paste(tile, keep, copy_paste)
                        ds.pasted += len(keep)
                    key = f"{it.key}_c{j:02d}"
                    if hard_window:
                        ds.hard_windows.append(key)
                    img = img_dir / f"{key}.jpg"
                    tile.save(img, quality=95)
                    write_label(lbl_dir / f"{key}.txt", keep, tile.width, tile.height)
                    written.append(LabelledImage(key, img, it.group, tuple(keep), split, it.source))
            except (UnidentifiedImageError, OSError, SyntaxError) as exc:
                ds.skipped.append(f"{it.source}: image {it.image_path} cannot be decoded: {exc}")
        return written

    base_train = emit(train, "train")
    base_val = emit(val, "val")
    if not base_train:
        raise DatasetError(f"no usable training image ({len(train)} annotated, {len(ds.skipped)} skipped: {ds.skipped[:3]})")
    factors = class_repeat_factors(base_train, repeat) if repeat.enabled else {c.class_id: 1.0 for c in TE_CLASSES}
    counts = repeat_counts(base_train, factors, seed) if repeat.enabled else [1] * len(base_train)
    img_dir, lbl_dir = root / "images" / "train", root / "labels" / "train"
    inst_before, inst_after = Counter(), Counter()
    for it, n in zip(base_train, counts):
        label = lbl_dir / f"{it.key}.txt"
        dups = []
        for b in it.boxes:
            inst_before[b[0]] += 1
            inst_after[b[0]] += n
        for k in range(1, n):
            _link(it.image_path, img_dir / f"{it.key}__r{k}{it.image_path.suffix}")
            dup = lbl_dir / f"{it.key}__r{k}.txt"
            shutil.copyfile(label, dup)
            dups.append(dup)
        if n == 0:  # dropped by down-sampling: not part of this training set
            it.image_path.unlink()
            label.unlink()
            continue
        ds.train_base.append((it.image_path, label, dups))
    ds.class_factors = factors
    ds.counts = {
        "train_images_before": len(base_train),
        "train_images_after": int(sum(counts)),
        "val_images": len(base_val),
        "copy_pasted_instances": ds.pasted,
        "instances_before": {TE_CLASSES[c].name: inst_before[c] for c in range(NUM_CLASSES)},
        "instances_after": {TE_CLASSES[c].name: inst_after[c] for c in range(NUM_CLASSES)},
        "val_instances": {
            TE_CLASSES[c].name: sum(1 for it in base_val for b in it.boxes if b[0] == c) for c in range(NUM_CLASSES)
        },
    }
    val_rel = "images/val" if base_val else "images/train"
    ds.data_yaml.write_text(
        "# written by te-label train-detector: the 13 OpenLane-V2 TE attributes, in id order\n"
        f"path: {json.dumps(str(root))}\ntrain: images/train\nval: {val_rel}\n"
        f"nc: {NUM_CLASSES}\nnames:\n" + "".join(f"  {c.class_id}: {c.name}\n" for c in TE_CLASSES)
    )
    for msg in ds.skipped:
        log(f"skipped: {msg}")
    return ds
