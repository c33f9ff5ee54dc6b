"""``unidepth``: UniDepth (V2 when the package has it), the method's depth network; metric z-depth.

Used only when the ``unidepth`` package imports. It is not on PyPI: install it from its
repository (``git clone https://github.com/lpiccinelli-eth/UniDepth && pip install -e UniDepth``,
into the same environment, with the torch pinned in ``constraints.txt``). Its code and weights are
CC BY-NC 4.0 (non-commercial). ``depth.model`` names a local checkpoint folder or a hub id such as
``lpiccinelli/unidepth-v2-vitl14``; UniDepth is given the camera's calibrated intrinsics.

Not exercised by the test suite beyond the missing-package error (the package is not installed
here); the call pattern follows UniDepth's documented ``model.infer(rgb, K)`` API.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np

from te_label.foundation.errors import ConfigError
from te_label.stages.depth.dense import DenseDepthBackend, DepthMap, model_key, torch_device

if TYPE_CHECKING:
    from te_label.foundation.records import CameraView

INSTALL_HINT = (
    "install it from https://github.com/lpiccinelli-eth/UniDepth (git clone, then `pip install -e UniDepth` "
    "with -c constraints.txt; it is not on PyPI and is CC BY-NC 4.0), or choose another backend: "
    "--depth-backend depth-anything | ultralytics-depth | size-prior"
)
EXAMPLE = "lpiccinelli/unidepth-v2-vitl14"


def import_unidepth():
    try:
        return importlib.import_module("unidepth.models")
    except ImportError as exc:
        raise ConfigError(
            f"depth backend unidepth needs the `unidepth` package, which cannot be imported ({exc}); {INSTALL_HINT}"
        ) from None


class UniDepthDepth(DenseDepthBackend):
    name = "unidepth"

    def __init__(
        self, model: Optional[str] = None, device: str = "cpu", cache_dir: Optional[str] = None, batch: int = 8, **options: object
    ) -> None:
        super().__init__(cache_dir=cache_dir, **options)
        models = import_unidepth()
        from te_label.stages.depth.depth_anything import resolve_model_source

        source, _ = resolve_model_source(model, self.name, EXAMPLE)
        cls = getattr(models, "UniDepthV2", None) or models.UniDepthV1
        self.device = torch_device(device, self.name)
        try:
            self.model = cls.from_pretrained(source).to(self.device).eval()
        except (OSError, ValueError) as exc:
            raise ConfigError(f"depth backend {self.name}: cannot load {source}: {exc}") from None
        self.max_batch = max(1, int(batch)) if self.device.type == "cuda" else 1
        self.model_key = model_key(self.name, source, cls=cls.__name__)

    def predict_maps(self, images: list[np.ndarray], views: Sequence["CameraView"]) -> list[DepthMap]:
        import torch

        rgb = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).to(self.device)
        K = torch.from_numpy(np.stack([v.camera.K for v in views]).astype(np.float32)).to(self.device)
        with torch.inference_mode():
            depth = self.model.infer(rgb, K)["depth"]  # (B, 1, H, W) metres, z-depth
        depth = depth.float().cpu().numpy().reshape(len(images), depth.shape[-2], depth.shape[-1])
        return [
            DepthMap(d, is_z_depth=True, is_metric=True, source_width_px=img.shape[1], source_height_px=img.shape[0])
            for d, img in zip(depth, images)
        ]
