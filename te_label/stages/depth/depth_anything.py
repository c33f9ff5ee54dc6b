"""``depth-anything``: Depth Anything V2 through transformers, metric z-depth.

Loaded with ``DepthAnythingForDepthEstimation`` and the image processor saved beside it
(``AutoImageProcessor``), from ``depth.model``: a local folder (read with
``local_files_only``, nothing is fetched) or a Hugging Face hub id that the user names (only
then may the network be reached, and ``HF_HUB_OFFLINE=1`` still forbids it). Nothing is loaded
without a named model.

Only metric checkpoints are accepted (``config.depth_estimation_type == "metric"``): their head
is ``sigmoid * max_depth`` metres (80 for the outdoor models, so depths saturate towards 80 m),
and the output is declared metric z-depth. The relative checkpoints predict affine-invariant
inverse depth, which is not a depth, and are refused.

Recommended: ``depth-anything/Depth-Anything-V2-Metric-Outdoor-Small-hf`` (fine-tuned on Virtual
KITTI 2). Licences: Depth Anything V2 Small is Apache-2.0; the relative Base, Large and Giant
models are CC-BY-NC-4.0 (non-commercial). The hub lists the metric checkpoints as Apache-2.0, but
the outdoor ones were fine-tuned on Virtual KITTI 2, whose own licence is CC BY-NC-SA 3.0: read
the model card of the checkpoint you use. Weights are the user's; te-label ships none.

The map is the network's output at its input resolution (the processor resizes keeping the
aspect ratio, to a multiple of 14, without padding, so the map covers the whole image).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np

from te_label.foundation.errors import ConfigError
from te_label.stages.depth.dense import DenseDepthBackend, DepthMap, model_key, torch_device

if TYPE_CHECKING:
    from te_label.foundation.records import CameraView

RECOMMENDED = "depth-anything/Depth-Anything-V2-Metric-Outdoor-Small-hf"


def resolve_model_source(model: Optional[str], backend: str, example: str) -> tuple[str, bool]:
    """(source, is_local): an existing path is local; ``org/name`` is a hub id; anything else is an error."""
    if not model:
        raise ConfigError(
            f"depth backend {backend} needs a model (depth.model / --depth-model): a local folder "
            f"or a hub id you name, e.g. {example}"
        )
    p = Path(model).expanduser()
    if p.exists():
        return str(p.resolve()), True
    looks_like_path = model.startswith((".", "/", "~")) or model.count("/") != 1 or "\\" in model
    if looks_like_path:
        raise ConfigError(f"depth backend {backend}: model folder {model} does not exist")
    return model, False


class DepthAnythingDepth(DenseDepthBackend):
    name = "depth-anything"

    def __init__(
        self, model: Optional[str] = None, device: str = "cpu", cache_dir: Optional[str] = None, batch: int = 8, **options: object
    ) -> None:
        super().__init__(cache_dir=cache_dir, **options)
        source, local = resolve_model_source(model, self.name, RECOMMENDED)
        try:
            import torch  # noqa: F401
            from transformers import AutoImageProcessor, DepthAnythingForDepthEstimation
            from transformers.utils import logging as hf_logging
        except ImportError as exc:
            raise ConfigError(
                f"depth backend {self.name} needs torch and transformers (pip install 'te-label[models]'): {exc}"
            ) from None
        hf_logging.disable_progress_bar()
        self.device = torch_device(device, self.name)
        try:
            self.processor = AutoImageProcessor.from_pretrained(source, local_files_only=local)
            self.model = DepthAnythingForDepthEstimation.from_pretrained(source, local_files_only=local)
        except (OSError, ValueError) as exc:
            where = f"folder {source}" if local else f"hub id {source!r}"
            raise ConfigError(
                f"depth backend {self.name}: cannot load a Depth Anything model and its image processor from {where}: {exc}"
            ) from None
        kind = getattr(self.model.config, "depth_estimation_type", "relative")
        if kind != "metric":
            raise ConfigError(
                f"depth backend {self.name}: {source} is a {kind} Depth Anything model (it predicts "
                f"relative inverse depth); use a metric checkpoint, e.g. {RECOMMENDED}"
            )
        self.model.to(self.device).eval()
        self.max_depth_m = float(self.model.config.max_depth)
        self.max_batch = max(1, int(batch)) if self.device.type == "cuda" else 1  # batching does not help on CPU
        self.source = source
        self.model_key = model_key(self.name, source, processor=self.processor.to_dict())

    def predict_maps(self, images: list[np.ndarray], views: Sequence["CameraView"]) -> list[DepthMap]:
        import torch

        inputs = self.processor(images=images, return_tensors="pt")
        pixel_values = inputs["pixel_values"].to(self.device, dtype=self.model.dtype)  # FP16 when the model was halved
        with torch.inference_mode():
            depth = self.model(pixel_values=pixel_values).predicted_depth  # (B, h, w) metres
        depth = depth.float().cpu().numpy()
        return [
            DepthMap(d, is_z_depth=True, is_metric=True, source_width_px=img.shape[1], source_height_px=img.shape[0])
            for d, img in zip(depth, images)
        ]
