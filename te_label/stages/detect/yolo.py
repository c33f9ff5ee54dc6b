"""An Ultralytics YOLO detector as a box source, with the method's multi-scale TTA.

Ultralytics objects stay inside this module: its results are converted at the border into
``Detection2D`` (TE class ids 0-12, boxes in image pixels). The model's class names map to the
13 TE classes by name (case, spaces and hyphens aside); a model with a name that does not map
is refused before any image is read, naming every such class.

Models: a weights file on disk (``.pt`` and the other formats Ultralytics loads) or a model yaml
(random weights: tests, benchmarks). A yaml may carry ``names:``, which te-label applies to the
built model (Ultralytics itself gives yaml models placeholder names "0", "1", ...);
:func:`te_model_yaml` writes such a yaml from an Ultralytics one (``yolo26n.yaml``). A name that
is neither a file on disk nor an Ultralytics model yaml is refused: nothing is downloaded.

TTA (the reference detector's: upscaling recalls small distant lights, downscaling helps large near
markings): the image is run at each scale of ``tta_scales`` (e.g. 0.7 ... 1.4)
by scaling the network input size (``imgsz * s``, a multiple of 32), without flips, and the
boxes of all scales are fused per class: weighted box fusion (ensemble-boxes; coordinates
score-weighted, score the cluster's maximum, so a TE found at one scale only keeps its score)
or NMS. This is not Ultralytics' ``augment=True`` (which only shrinks, and flips).

Tiling (``tile``, :mod:`te_label.stages.detect.tiling`): overlapping windows at native resolution
next to the whole-image pass(es), fused by the same box fusion. Per-class thresholds
(``threshold="card"``): each class keeps the boxes scoring at least the model card's
``class_thresholds[name]`` (chosen on validation for a target precision by ``te-label
calibrate-detect``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from te_label.foundation.errors import ConfigError, FrameError
from te_label.foundation.records import Box2D, Detection2D, Frame
from te_label.foundation.records.classes import NUM_CLASSES, TE_CLASSES
from te_label.io.datasets.images import FrameImages, decode_checked
from te_label.io.datasets.images import decode_bgr as decode_bgr  # re-exported: detect.stream, benchmarks, tests
from te_label.stages.detect.tiling import Window, tile_windows, uncut

TE_NAMES = tuple(c.name for c in TE_CLASSES)
# Detectors shipped inside the package, by the name users give as --model.
BUILTIN_MODELS = {"te-label-sample": "te-yolo26n-sample.pt"}
BUILTIN_DEFAULT = "te-label-sample"
DEFAULT_IMGSZ = 1280  # for weights without a model card: tiny, distant lights want a large input
CARD_KEY = "te_label_model_card"
_BY_NORMALIZED = {c.name: c.class_id for c in TE_CLASSES}
TTA_FUSIONS = ("wbf", "nms")
CUDA_DEFAULT_BATCH = 16
# Decode threads ahead of the model. On the CPU the model's own threads already use every core, so
# one decoder keeps ahead and more only compete with them (make bench-detect on 2 cores: one or two
# are level with the bare loop, within the machine's noise); a GPU leaves the cores to the decoders.
CPU_DEFAULT_DECODE_WORKERS = 1
CUDA_DEFAULT_DECODE_WORKERS = 4


def warn(message: str) -> None:
    import sys

    print(f"warning: {message}", file=sys.stderr)


def _normalize(name: object) -> str:
    return re.sub(r"[\s\-]+", "_", str(name).strip().lower())


def class_map(names: dict, model_ref: object) -> dict[int, int]:
    """Model class index -> TE class id, by name; ConfigError naming every unmapped class."""
    mapping, unmapped = {}, []
    for idx, name in sorted((int(k), v) for k, v in dict(names).items()):
        te = _BY_NORMALIZED.get(_normalize(name))
        if te is None:
            unmapped.append(f"{idx}: {name!r}")
        else:
            mapping[idx] = te
    if unmapped or not mapping:
        hint = ""
        if names and all(str(v) == str(k) for k, v in dict(names).items()):
            hint = (
                " (placeholder names of a model built from a yaml: add `names:` with the TE names to the yaml, "
                "e.g. te_label.stages.detect.yolo.te_model_yaml, or train one with te-label train-detector)"
            )
        shown = ", ".join(unmapped[:20]) + (f", ... ({len(unmapped)} in all)" if len(unmapped) > 20 else "")
        raise ConfigError(
            f"model {model_ref}: class names that are not TE classes: {shown or 'none at all'}; "
            f"the TE classes are {list(TE_NAMES)}{hint}"
        )
    return mapping


def _ultralytics_cfg_yaml(name: str) -> Optional[Path]:
    from te_label.stages.detect.offline import ultralytics_module

    root = Path(ultralytics_module().__file__).parent / "cfg" / "models"
    unified = re.sub(r"(\d+)([nslmx])(.+)?$", r"\1\3", name)
    for candidate in (name, unified):
        found = sorted(root.rglob(candidate))
        if found:
            return found[0]
    return None


def builtin_model_path(name: str) -> Path:
    """The weights file of a detector shipped with te-label (``BUILTIN_MODELS``)."""
    return Path(__file__).parent / "weights" / BUILTIN_MODELS[name]


def resolve_model(ref: str | Path) -> str:
    """A model reference Ultralytics can load without a download, or ConfigError.

    A built-in name (``te-label-sample``) resolves to the weights shipped in the package.
    """
    if ref is None or str(ref).strip() == "":
        raise ConfigError("no detector model given (--model weights.pt, a model yaml, or te-label-sample)")
    s = str(ref)
    if s in BUILTIN_MODELS:
        path = builtin_model_path(s)
        if not path.is_file():
            raise ConfigError(f"built-in model {s}: its weights {path} are missing from this installation")
        return str(path)
    if re.match(r"^[a-z]+://", s, re.I):
        raise ConfigError(f"model {s}: te-label does not download models; give a file on disk")
    p = Path(s).expanduser()
    if p.exists():
        return str(p.resolve())
    if p.suffix.lower() in (".yaml", ".yml") and len(p.parts) == 1 and _ultralytics_cfg_yaml(p.name) is not None:
        return p.name  # an Ultralytics model yaml (random weights)
    raise ConfigError(
        f"model {s} does not exist on disk (te-label never downloads weights; give a weights file, "
        f"an Ultralytics model yaml such as yolo26n.yaml, a built-in model ({', '.join(BUILTIN_MODELS)}), "
        "or train one with te-label train-detector)"
    )


def card_path(weights: str | Path) -> Path:
    """Where the model card of a weights file lies: beside it, same stem, ``.json``."""
    return Path(weights).with_suffix(".json")


def read_model_card(resolved: str | Path) -> dict:
    """The te-label model card beside a weights file (written by ``train-detector``), or ``{}``.

    The card says at which input size the model detects best (``detect_imgsz``: a model trained
    on windows sees TEs at ``imgsz / crop`` of their size) and what it was trained on. A JSON
    beside the weights that is not a te-label card is ignored; a card that cannot be read is an
    error naming it.
    """
    path = card_path(resolved)
    if not str(resolved).lower().endswith(".pt") or not path.is_file():
        return {}
    import json

    try:
        card = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"model card {path} cannot be read: {exc}") from None
    if not isinstance(card, dict) or CARD_KEY not in card:
        return {}
    imgsz = card.get("detect_imgsz")
    if imgsz is not None and (not isinstance(imgsz, int) or imgsz < 32):
        raise ConfigError(f"model card {path}: detect_imgsz must be an integer >= 32, got {imgsz!r}")
    return card


def card_thresholds(card: dict, model_ref: str) -> np.ndarray:
    """Per TE class id, the score threshold of the model card's ``class_thresholds`` (by class name)."""
    th = card.get("class_thresholds")
    if not isinstance(th, dict) or not th:
        raise ConfigError(
            f"detect threshold 'card': the model card of {model_ref} has no class_thresholds "
            "(te-label calibrate-detect writes them)"
        )
    missing = [c.name for c in TE_CLASSES if c.name not in th]
    if missing:
        raise ConfigError(f"detect threshold 'card': the model card of {model_ref} has no threshold for {missing}")
    return np.array([float(th[c.name]) for c in TE_CLASSES], dtype=np.float64)


def te_model_yaml(base: str, out: str | Path) -> Path:
    """Write an Ultralytics model yaml for the 13 TE classes (``nc: 13`` and ``names:``).

    ``base`` is an Ultralytics model yaml (``yolo26n.yaml``, ``yolo11s.yaml``, ``yolov8n.yaml``)
    or a yaml file; the scale letter of its name is kept in the written name, where Ultralytics
    reads it: ``out`` is a folder, or a file whose stem carries the scale (``te-yolo26n.yaml``).
    """
    import yaml

    resolved = resolve_model(base)
    src = Path(resolved) if Path(resolved).is_file() else _ultralytics_cfg_yaml(resolved)
    assert src is not None
    d = yaml.safe_load(src.read_text())
    stem = Path(base).stem
    m = re.search(r"yolo(e-)?[v]?\d+([nslmxe])", stem)
    out = Path(out)
    if out.suffix.lower() not in (".yaml", ".yml"):
        out.mkdir(parents=True, exist_ok=True)
        out = out / f"te-{stem}.yaml"
    if m and "scales" in d:
        d["scale"] = m.group(2)
    d["nc"] = NUM_CLASSES
    d["names"] = list(TE_NAMES)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(f"# te-label: {stem} for the 13 TE classes\n" + yaml.safe_dump(d, sort_keys=False))
    return out


def load_yolo(ref: str | Path):
    """An Ultralytics ``YOLO`` detection model (offline), with yaml ``names`` applied."""
    from te_label.stages.detect.offline import ultralytics_module

    ultralytics_module()
    from ultralytics import YOLO

    resolved = resolve_model(ref)
    try:
        model = YOLO(resolved, task="detect")
    except Exception as exc:  # noqa: BLE001 - Ultralytics raises many kinds; the user needs the file and reason
        raise ConfigError(f"model {ref} cannot be loaded: {type(exc).__name__}: {exc}") from None
    if model.task != "detect":
        raise ConfigError(f"model {ref} is a {model.task!r} model; te-label needs a detection model")
    if resolved.lower().endswith((".yaml", ".yml")):
        import yaml

        path = Path(resolved) if Path(resolved).is_file() else _ultralytics_cfg_yaml(resolved)
        names = (yaml.safe_load(path.read_text()) or {}).get("names") if path else None
        if names is not None:
            names = dict(enumerate(names)) if isinstance(names, list) else {int(k): v for k, v in names.items()}
            nc = model.model.yaml.get("nc")
            if len(names) != nc:
                raise ConfigError(f"model yaml {ref}: {len(names)} names for nc={nc} classes")
            model.model.names = names
    return model


def scaled_imgsz(imgsz: int, scale: float, stride: int = 32) -> int:
    return max(stride, int(round(imgsz * scale / stride)) * stride)


@dataclass(frozen=True)
class Letterboxed:
    """An image resized and padded to a network input size (what the model sees), and the way back.

    Made where the image is decoded (a decode worker), so the model's thread only runs the model.
    The geometry is Ultralytics' own rectangular letterbox for ``.pt`` models (scale the long side
    to ``imgsz``, pad each side to a multiple of the stride, centred, grey 114), so that its
    predictor finds nothing left to resize and the boxes equal those of ``predict`` on the image.
    """

    pixels: np.ndarray  # BGR uint8 (H, W, 3), H and W multiples of the stride
    ratio_x: float  # network pixels per image pixel: the resized size over the image's (exact, after rounding)
    ratio_y: float
    left_px: int
    top_px: int
    width_px: int  # the image's own size
    height_px: int
    window: Optional[Window] = None  # a tile: the window of the whole image it was cut from

    def to_image(self, xyxy: np.ndarray) -> np.ndarray:
        """Boxes in network pixels -> image pixels, clipped to the image."""
        out = np.asarray(xyxy, dtype=np.float64) - [self.left_px, self.top_px, self.left_px, self.top_px]
        out /= [self.ratio_x, self.ratio_y, self.ratio_x, self.ratio_y]
        out[:, [0, 2]] = out[:, [0, 2]].clip(0, self.width_px)
        out[:, [1, 3]] = out[:, [1, 3]].clip(0, self.height_px)
        if self.window is not None:
            out += [self.window.x0, self.window.y0, self.window.x0, self.window.y0]
        return out


def letterbox(image: np.ndarray, imgsz: int, stride: int = 32) -> Letterboxed:
    import cv2

    h, w = image.shape[:2]
    r = min(imgsz / h, imgsz / w)
    new_w, new_h = max(round(w * r), 1), max(round(h * r), 1)
    dw, dh = ((imgsz - new_w) % stride) / 2, ((imgsz - new_h) % stride) / 2
    top, bottom, left, right = round(dh - 0.1), round(dh + 0.1), round(dw - 0.1), round(dw + 0.1)
    pixels = image if (new_w, new_h) == (w, h) else cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    if top or bottom or left or right:
        pixels = cv2.copyMakeBorder(pixels, top, bottom, left, right, cv2.BORDER_CONSTANT, value=(114, 114, 114))
    return Letterboxed(pixels, new_w / w, new_h / h, left, top, w, h)


@dataclass(frozen=True)
class RawBoxes:
    """Boxes of one image in its pixels: ``xyxy`` (N, 4), ``scores`` (N,), TE ``class_ids`` (N,)."""

    xyxy: np.ndarray
    scores: np.ndarray
    class_ids: np.ndarray

    @staticmethod
    def empty() -> "RawBoxes":
        return RawBoxes(np.zeros((0, 4)), np.zeros((0,)), np.zeros((0,), dtype=np.int64))

    def __len__(self) -> int:
        return len(self.scores)


def fuse_boxes(
    per_scale: Sequence[RawBoxes],
    width: int,
    height: int,
    method: str = "wbf",
    iou_thr: float = 0.55,
    conf: float = 0.0,
    max_det: int = 100,
) -> RawBoxes:
    """Fuse the boxes of several scales of one image, per class (``wbf`` or ``nms``)."""
    per_scale = [b for b in per_scale if len(b)]
    if not per_scale:
        return RawBoxes.empty()
    if method == "wbf":
        from ensemble_boxes import weighted_boxes_fusion

        norm = np.array([width, height, width, height], dtype=np.float64)
        boxes = [np.clip(b.xyxy / norm, 0.0, 1.0) for b in per_scale]
        xyxy, scores, labels = weighted_boxes_fusion(
            boxes,
            [b.scores for b in per_scale],
            [b.class_ids for b in per_scale],
            iou_thr=iou_thr,
            skip_box_thr=conf,
            conf_type="max",
        )
        xyxy = np.asarray(xyxy, dtype=np.float64) * norm
        out = RawBoxes(xyxy, np.asarray(scores, dtype=np.float64), np.asarray(labels).astype(np.int64))
    elif method == "nms":
        import torch
        import torchvision

        xyxy = np.concatenate([b.xyxy for b in per_scale])
        scores = np.concatenate([b.scores for b in per_scale])
        labels = np.concatenate([b.class_ids for b in per_scale])
        keep = torchvision.ops.batched_nms(
            torch.as_tensor(xyxy, dtype=torch.float32),
            torch.as_tensor(scores, dtype=torch.float32),
            torch.as_tensor(labels),
            iou_thr,
        ).numpy()
        out = RawBoxes(xyxy[keep], scores[keep], labels[keep])
    else:
        raise ConfigError(f"unknown TTA fusion {method!r} (known: {list(TTA_FUSIONS)})")
    order = np.argsort(-out.scores, kind="stable")[:max_det]
    sel = order[out.scores[order] >= conf]
    return RawBoxes(out.xyxy[sel], out.scores[sel], out.class_ids[sel])


def sanitize(raw: RawBoxes, width: int, height: int, min_side_px: float = 1.0) -> RawBoxes:
    """Boxes clipped to the image; boxes thinner than ``min_side_px`` dropped (never a frame error)."""
    if not len(raw):
        return raw
    xyxy = raw.xyxy.copy()
    xyxy[:, [0, 2]] = np.clip(xyxy[:, [0, 2]], 0, width)
    xyxy[:, [1, 3]] = np.clip(xyxy[:, [1, 3]], 0, height)
    ok = np.isfinite(xyxy).all(1) & (xyxy[:, 2] - xyxy[:, 0] >= min_side_px) & (xyxy[:, 3] - xyxy[:, 1] >= min_side_px)
    return RawBoxes(xyxy[ok], raw.scores[ok], raw.class_ids[ok])


def decode_image_file(path: str | Path) -> np.ndarray:
    """An image file as a BGR uint8 array; OSError/ValueError when it is missing or bad.

    The structure check of the pipeline's images runs first (``decode_checked``): libjpeg decodes a
    JPEG with a block of garbage in it with a warning only, which training's pseudo-labels would take.
    """
    try:
        img = decode_checked(Path(path).read_bytes())
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    if img is None:
        raise ValueError(f"{path} is not an image OpenCV can decode")
    return img


class YoloDetector:
    """Box source backed by an Ultralytics YOLO model (``open_box_source("detector", model, ...)``)."""

    name = "detector"

    def __init__(
        self,
        model: Optional[str] = None,
        cameras: Sequence[str] = ("CAM_FRONT",),
        imgsz: Optional[int] = None,
        conf: float = 0.25,
        iou: float = 0.6,
        max_det: int = 100,
        device: str = "cpu",
        tta_scales: Optional[Sequence[float]] = None,
        tta_fusion: str = "wbf",
        tta_iou: float = 0.55,
        batch: Optional[int] = None,
        decode_workers: Optional[int] = None,
        tile: Optional[int] = None,
        tile_overlap: Optional[int] = None,
        tile_zoom: Optional[float] = None,
        threshold: Optional[str] = None,
        **_: object,
    ) -> None:
        if imgsz is not None and int(imgsz) < 32:
            raise ConfigError(f"detect imgsz must be >= 32, got {imgsz}")
        if not 0.0 <= float(conf) < 1.0 or not 0.0 < float(iou) <= 1.0 or not 0.0 < float(tta_iou) <= 1.0:
            raise ConfigError(f"detect conf must lie in [0, 1) and iou, tta_iou in (0, 1]; got {conf}, {iou}, {tta_iou}")
        if int(max_det) < 1:
            raise ConfigError(f"detect max_det must be >= 1, got {max_det}")
        scales = tuple(float(s) for s in tta_scales) if tta_scales else None
        if scales is not None and any(not (0.1 <= s <= 4.0) or not math.isfinite(s) for s in scales):
            raise ConfigError(f"tta_scales must lie in [0.1, 4], got {list(scales)}")
        if tta_fusion not in TTA_FUSIONS:
            raise ConfigError(f"unknown TTA fusion {tta_fusion!r} (known: {list(TTA_FUSIONS)})")
        if decode_workers is not None and int(decode_workers) < 1:
            raise ConfigError(f"decode_workers must be >= 1, got {decode_workers}")
        self.tile = int(tile) if tile else None
        self.tile_overlap = int(tile_overlap) if tile_overlap is not None else (self.tile // 4 if self.tile else 0)
        self.tile_zoom = float(tile_zoom) if tile_zoom is not None else 1.0
        if self.tile is not None:
            tile_windows(self.tile, self.tile, self.tile, self.tile_overlap)  # validates tile and overlap
            if not 0.25 <= self.tile_zoom <= 4.0:
                raise ConfigError(f"detect tile_zoom must lie in [0.25, 4], got {tile_zoom}")
        if threshold not in (None, "card"):
            raise ConfigError(f"detect threshold must be 'card' (the model card's per-class thresholds), got {threshold!r}")
        from te_label.stages.detect.offline import ultralytics_module

        ultralytics_module()  # offline settings before anything imports torch or Ultralytics
        self.device = self._device(str(device))
        if model is None:
            model = BUILTIN_DEFAULT
            warn(
                f"detector: no model given, using the built-in {BUILTIN_DEFAULT}, which only knows te-label's generated "
                "sample; real data needs weights trained on OpenLane-V2 with te-label train-detector (--model)"
            )
        self.model_ref = str(model)
        self.model = load_yolo(model)
        self.class_ids = class_map(self.model.names, model)  # before any image is read
        self.card = read_model_card(resolve_model(model))
        self.threshold = threshold
        self.class_conf: Optional[np.ndarray] = None  # per TE class id, with threshold="card"
        if threshold == "card":
            self.class_conf = card_thresholds(self.card, self.model_ref)
            conf = min(float(conf), float(self.class_conf.min()))
        imgsz = imgsz or self.card.get("detect_imgsz") or DEFAULT_IMGSZ
        self._lut = np.full(max(self.class_ids) + 1, -1, dtype=np.int64)
        for idx, te in self.class_ids.items():
            self._lut[idx] = te
        self.cameras = tuple(cameras)
        self.imgsz, self.conf, self.iou, self.max_det = int(imgsz), float(conf), float(iou), int(max_det)
        self.tta_scales, self.tta_fusion, self.tta_iou = scales, tta_fusion, float(tta_iou)
        self.batch = int(batch) if batch else (CUDA_DEFAULT_BATCH if self.device.startswith("cuda") else 1)
        if self.batch < 1:
            raise ConfigError(f"detect batch must be >= 1, got {batch}")
        # where te-label detect letterboxes (detect.stream): on CUDA in the decode workers, so the thread that
        # feeds the GPU only runs the model; on the CPU in the model's thread, whose torch threads hold the
        # cores anyway (a worker would only compete with them; bench-detect --letterbox-ab compares)
        self.letterbox_in_workers = self.device.startswith("cuda")
        self.stride = max(32, int(max(getattr(self.model.model, "stride", [32]))))
        self.imgsz = max(self.stride, math.ceil(self.imgsz / self.stride) * self.stride)  # as Ultralytics rounds it
        self.decode_workers = int(
            decode_workers or (CUDA_DEFAULT_DECODE_WORKERS if self.device.startswith("cuda") else CPU_DEFAULT_DECODE_WORKERS)
        )
        self.half = self.device.startswith("cuda")

    @staticmethod
    def _device(device: str) -> str:
        import torch

        d = device.strip().lower()
        if d == "auto":
            return "cuda:0" if torch.cuda.is_available() else "cpu"
        if d == "cpu":
            return d
        m = re.fullmatch(r"cuda(?::(\d+))?|(\d+)", d)
        if not m:
            raise ConfigError(f"unknown device {device!r} (use cpu, cuda, cuda:N or auto)")
        index = int(m.group(1) or m.group(2) or 0)
        if not torch.cuda.is_available() or index >= torch.cuda.device_count():
            raise ConfigError(
                f"device {device!r} is not available (CUDA devices: {torch.cuda.device_count() if torch.cuda.is_available() else 0})"
            )
        return f"cuda:{index}"

    def settings(self) -> dict:
        return {
            "model": self.model_ref,
            "model_card": self.card.get("name"),
            "imgsz": self.imgsz,
            "conf": self.conf,
            "iou": self.iou,
            "max_det": self.max_det,
            "device": self.device,
            "half": self.half,
            "batch": self.batch,
            "decode_workers": self.decode_workers,
            "tta_scales": list(self.tta_scales) if self.tta_scales else None,
            "tta_fusion": self.tta_fusion if self.tta_scales else None,
            "tta_iou": self.tta_iou if self.tta_scales else None,
            "tile": self.tile,
            "tile_overlap": self.tile_overlap if self.tile else None,
            "tile_zoom": self.tile_zoom if self.tile else None,
            "threshold": self.threshold,
            "class_thresholds": None
            if self.class_conf is None
            else {c.name: float(self.class_conf[c.class_id]) for c in TE_CLASSES},
            "classes": {int(k): str(v) for k, v in self.model.names.items()},
        }

    # -- inference ------------------------------------------------------------------------

    def input_sizes(self) -> tuple[int, ...]:
        """The network input size of each scale the model runs at (one without TTA)."""
        return tuple(scaled_imgsz(self.imgsz, s) for s in self.tta_scales) if self.tta_scales else (self.imgsz,)

    def tile_imgsz(self) -> int:
        """The network input of a window (its side at ``tile_zoom`` times native resolution)."""
        assert self.tile is not None
        return scaled_imgsz(self.tile, self.tile_zoom, self.stride)

    def prepare(self, image: np.ndarray) -> list[Letterboxed]:
        """The image letterboxed for each input size (``detect_frames`` runs this in its decode workers),
        then, with tiling, each window letterboxed to the window input size."""
        out = [letterbox(image, size, self.stride) for size in self.input_sizes()]
        if self.tile:
            h, w = image.shape[:2]
            size = self.tile_imgsz()
            for win in tile_windows(w, h, self.tile, self.tile_overlap):
                lb = letterbox(np.ascontiguousarray(image[win.y0 : win.y1, win.x0 : win.x1]), size, self.stride)
                out.append(Letterboxed(lb.pixels, lb.ratio_x, lb.ratio_y, lb.left_px, lb.top_px, lb.width_px, lb.height_px, win))
        return out

    def _predict(self, boxed: Sequence[Letterboxed], imgsz: int) -> list[RawBoxes]:
        """Boxes in image pixels of letterboxed images of one input size."""
        extra = {"quantize": 16} if self.half else {}
        results = self.model.predict(
            [b.pixels for b in boxed],
            imgsz=imgsz,
            conf=self.conf,
            iou=self.iou,
            max_det=self.max_det,
            device=self.device,
            verbose=False,
            save=False,
            **extra,
        )
        out = []
        for r, lb in zip(results, boxed):
            b = r.boxes
            if b is None or len(b) == 0:
                out.append(RawBoxes.empty())
                continue
            cls = b.cls.cpu().numpy().astype(np.int64)
            te = self._lut[np.clip(cls, 0, len(self._lut) - 1)]
            keep = (cls < len(self._lut)) & (te >= 0)
            xyxy = lb.to_image(b.xyxy.cpu().numpy().astype(np.float64)[keep])
            out.append(RawBoxes(xyxy, b.conf.cpu().numpy().astype(np.float64)[keep], te[keep]))
        return out

    def predict_scales(self, images: Sequence[np.ndarray], scales: Sequence[float]) -> list[list[RawBoxes]]:
        """Per image, the boxes at each scale (no fusion): ``out[i][k]`` for image i, scale k."""
        per_scale = []
        for s in scales:
            size = scaled_imgsz(self.imgsz, s)
            per_scale.append(self._predict([letterbox(im, size, self.stride) for im in images], size))
        return [[per_scale[k][i] for k in range(len(scales))] for i in range(len(images))]

    def detect_prepared(self, prepared: Sequence[Sequence[Letterboxed]]) -> list[RawBoxes]:
        """Boxes per image from its ``prepare`` output (TE class ids, image pixels), TTA-fused when set."""
        if not prepared:
            return []
        sizes = self.input_sizes()
        n = len(sizes)
        out = []
        for start in range(0, len(prepared), self.batch):
            chunk = prepared[start : start + self.batch]
            per_scale = [self._predict([p[k] for p in chunk], size) for k, size in enumerate(sizes)]
            tiles: list[list[RawBoxes]] = [[] for _ in chunk]
            if self.tile:
                flat = [(i, lb) for i, p in enumerate(chunk) for lb in p[n:]]
                tsize = self.tile_imgsz()
                for j in range(0, len(flat), max(self.batch, 8)):
                    part = flat[j : j + max(self.batch, 8)]
                    for (i, lb), raw in zip(part, self._predict([lb for _, lb in part], tsize)):
                        assert lb.window is not None
                        keep = uncut(raw.xyxy, lb.window, chunk[i][0].width_px, chunk[i][0].height_px)
                        tiles[i].append(RawBoxes(raw.xyxy[keep], raw.scores[keep], raw.class_ids[keep]))
            for i, p in enumerate(chunk):
                w, h = p[0].width_px, p[0].height_px
                passes = [per_scale[k][i] for k in range(n)]
                if self.tile:
                    t = [b for b in tiles[i] if len(b)]
                    passes.append(
                        RawBoxes(
                            np.concatenate([b.xyxy for b in t]),
                            np.concatenate([b.scores for b in t]),
                            np.concatenate([b.class_ids for b in t]),
                        )
                        if t
                        else RawBoxes.empty()
                    )
                raw = (
                    passes[0]
                    if len(passes) == 1
                    else fuse_boxes(passes, w, h, self.tta_fusion, self.tta_iou, self.conf, self.max_det)
                )
                if self.class_conf is not None and len(raw):
                    keep = raw.scores >= self.class_conf[raw.class_ids]
                    raw = RawBoxes(raw.xyxy[keep], raw.scores[keep], raw.class_ids[keep])
                out.append(sanitize(raw, w, h))
        return out

    def detect_images(self, images: Sequence[np.ndarray]) -> list[RawBoxes]:
        """Boxes per BGR image (TE class ids, image pixels), TTA-fused when ``tta_scales`` is set."""
        return self.detect_prepared([self.prepare(im) for im in images])

    @staticmethod
    def detections(camera: str, raw: RawBoxes) -> list[Detection2D]:
        return [
            Detection2D(
                camera, Box2D(*(float(v) for v in raw.xyxy[i])), int(raw.class_ids[i]), float(raw.scores[i]), f"{camera}:{i}"
            )
            for i in range(len(raw))
        ]

    reads_images = True  # boxes_for takes the frame's shared FrameImages (one decode per image for every model)

    def boxes_for(self, frame: Frame, images: Optional[FrameImages] = None) -> list[Detection2D]:
        """The frame's detections in the detector's cameras (decoded and run now, one frame).

        With ``images`` (the frame's decoded images, shared with the depth network) each image is
        decoded there, once; without, here.
        """
        token = frame.key.frame_token
        views = []
        for cam in self.cameras:
            try:
                views.append(frame.camera(cam))
            except KeyError as exc:
                raise FrameError(token, str(exc.args[0]), None, "detect") from None
        shared = images if images is not None else FrameImages(token)
        bgr = [shared.bgr(v) for v in views]
        out: list[Detection2D] = []
        for view, raw in zip(views, self.detect_images(bgr)):
            out.extend(self.detections(view.name, raw))
        return out
