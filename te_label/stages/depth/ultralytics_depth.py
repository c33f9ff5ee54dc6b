"""``ultralytics-depth``: Ultralytics' monocular depth task (``yolo26*-depth``), z-depth.

``depth.model`` is a ``*-depth.yaml`` (a packaged name such as ``yolo26n-depth.yaml`` or a file:
random weights, for tests) or a ``.pt`` file on disk (a ``.pt`` that is not on disk is refused
rather than downloaded). The weights must be a depth-task model.

What the network gives (Ultralytics 8.4, ``nn.modules.head.Depth``): a positive map at a quarter of
the input resolution, ``exp(cal_a * log_depth + cal_b)``. The head is trained with a
scale-invariant log loss, so the raw output has no absolute scale; the scale comes from the
log-affine calibration buffers ``cal_a`` / ``cal_b`` (``Model.calibrate()``, or the trainer's
automatic post-training calibration against metric ground truth). This backend therefore
declares the map metric only when the head is calibrated (``cal_a != 1`` or ``cal_b != 0``) or
when ``depth.metric: true`` says so (weights you know are metric); otherwise it refuses to start,
since a relative map cannot pick a LiDAR depth. The depth datasets it is trained on (KITTI, NYU,
...) hold z-depth, so the map is declared z-depth.

Input: like Ultralytics' ``DepthPredictor`` (``scale_fill``), the RGB image is stretched to
``imgsz x imgsz`` (default 640, a multiple of the stride) with bilinear resizing and scaled to
[0, 1]. The map kept is the head's (imgsz/4)^2 output; Ultralytics' predictor upsamples it to the
image with ``align_corners=True``, the sampling here uses cell centers (differences are below one
map cell). Licence: Ultralytics is AGPL-3.0 (or its enterprise licence).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np

from te_label.foundation.errors import ConfigError
from te_label.stages.depth.dense import DenseDepthBackend, DepthMap, model_key, torch_device

if TYPE_CHECKING:
    from te_label.foundation.records import CameraView

DEFAULT_IMGSZ = 640


class UltralyticsDepth(DenseDepthBackend):
    name = "ultralytics-depth"

    def __init__(
        self,
        model: Optional[str] = None,
        device: str = "cpu",
        cache_dir: Optional[str] = None,
        imgsz: Optional[int] = None,
        metric: Optional[bool] = None,
        batch: int = 8,
        **options: object,
    ) -> None:
        super().__init__(cache_dir=cache_dir, **options)
        if not model:
            raise ConfigError(
                f"depth backend {self.name} needs a model (depth.model / --depth-model): a *-depth.yaml "
                "(random weights) or a depth .pt file on disk"
            )
        path = Path(model).expanduser()
        if model.endswith(".pt") and not path.is_file():
            raise ConfigError(f"depth backend {self.name}: weights file {model} does not exist (weights are never downloaded)")
        if not model.endswith((".pt", ".yaml", ".yml")):
            raise ConfigError(f"depth backend {self.name}: model must be a .pt weights file or a *-depth.yaml, got {model!r}")
        try:
            import torch  # noqa: F401

            from te_label.stages.detect.offline import ultralytics_module

            YOLO = ultralytics_module(f"depth backend {self.name}").YOLO  # offline settings before Ultralytics' first import
        except ImportError as exc:
            raise ConfigError(
                f"depth backend {self.name} needs ultralytics and torch (pip install 'te-label[models]'): {exc}"
            ) from None
        self.device = torch_device(device, self.name)
        try:
            yolo = YOLO(str(path) if path.exists() else model, task="depth")
        except (FileNotFoundError, OSError, ValueError, KeyError, RuntimeError, TypeError) as exc:
            raise ConfigError(f"depth backend {self.name}: cannot load {model}: {exc}") from None
        if yolo.task != "depth":
            raise ConfigError(f"depth backend {self.name}: {model} is a {yolo.task} model, not a depth model")
        self.net = yolo.model.to(self.device).eval()
        head = self.net.model[-1]
        if not hasattr(head, "cal_a"):
            raise ConfigError(f"depth backend {self.name}: {model} has no Depth head")
        cal_a, cal_b = float(head.cal_a.item()), float(head.cal_b.item())
        self.calibrated = (cal_a, cal_b) != (1.0, 0.0)
        self.is_metric = self.calibrated if metric is None else bool(metric)
        if not self.is_metric:
            raise ConfigError(
                f"depth backend {self.name}: {model} is not calibrated to metres (Depth head cal_a={cal_a}, cal_b={cal_b}: "
                "the scale-invariant head's output has no absolute scale); calibrate it (Model.calibrate) or set "
                "depth.metric: true if you know its output is metric"
            )
        stride = int(max(self.net.stride.max().item(), 32)) if hasattr(self.net, "stride") else 32
        size = int(imgsz or DEFAULT_IMGSZ)
        self.imgsz = max(stride, int(round(size / stride)) * stride)
        self.max_batch = max(1, int(batch)) if self.device.type == "cuda" else 1
        self.source = str(path.resolve()) if path.exists() else model
        self.model_key = model_key(self.name, self.source, imgsz=self.imgsz, cal=(cal_a, cal_b), metric=self.is_metric)

    def predict_maps(self, images: list[np.ndarray], views: Sequence["CameraView"]) -> list[DepthMap]:
        import cv2
        import torch

        batch = np.stack([cv2.resize(img, (self.imgsz, self.imgsz), interpolation=cv2.INTER_LINEAR) for img in images])
        x = torch.from_numpy(batch).to(self.device).permute(0, 3, 1, 2).float().div_(255.0)
        with torch.inference_mode():
            out = self.net(x)
        if isinstance(out, (tuple, list)):
            out = out[0]
        if isinstance(out, dict):
            out = out["depth"]
        depth = out.float().cpu().numpy().reshape(len(images), out.shape[-2], out.shape[-1])
        return [
            DepthMap(d, is_z_depth=True, is_metric=self.is_metric, source_width_px=img.shape[1], source_height_px=img.shape[0])
            for d, img in zip(depth, images)
        ]
