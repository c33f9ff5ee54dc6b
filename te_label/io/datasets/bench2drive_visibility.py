"""How much of a Bench2Drive light's box a camera really sees, from the clip's depth images.

The depth images (``camera/depth_<cam>/%05d.png``) are what Bench2Drive ``tools/data_collect.py``
writes (commit 7ec25d1: L108-113 convert, L765-770 write): the CARLA depth camera's BGR code
decoded by ``convert_depth`` (``tools/utils.py`` L150-158:
``(B * 65536 + G * 256 + R) / (256^3 - 1) * 1000``, planar depth in metres, float16), then
``cv2.imwrite`` of that float array to PNG, which OpenCV converts to 8 bits: depth in whole metres,
saturating at 255 (sky and anything at 255 m or more). Bench2DriveZoo reads them back with
``cv2.imread(...)[:, :, 0]`` (``mmcv/datasets/prepare_B2D.py`` L249 at commit 10a2e5d) and
drops a box whose vertices this depth shows occluded (L313-326: ``calculate_occlusion_stats`` /
``point_is_occluded`` of ``mmcv/datasets/vis_utils.py`` L220-236, L281-311: a vertex is hidden when the four diagonal neighbours
of its pixel are all nearer than it).

Here a light is tested by its whole box, not by its 8 vertices (the vertices behind the light's
own face are hidden by the light itself): a grid of pixel centres over the projected box (its
bounding rectangle, unclipped; at most ``MAX_SAMPLES_PER_AXIS`` a side) is read from the depth
image; a sample is *hidden* when it lies outside the image or the depth there is nearer than the
box's nearest corner by more than ``margin_m`` (default 1 m: the 8-bit rounding, +-0.5 m, and a
little slack). The visible fraction is the share of samples not hidden. Background behind the
light (farther, or saturated at 255) counts as visible, as it should: only something in front of
the light hides it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from te_label.foundation.errors import FrameError

OCCLUSION_MARGIN_M = 1.0
MAX_SAMPLES_PER_AXIS = 48
DEPTH_SATURATION_M = 255.0


def read_depth_png(path: Path, frame_token: str, width_px: int, height_px: int) -> np.ndarray:
    """A Bench2Drive depth image as (H, W) float32 metres (8-bit, saturating at 255 m); FrameError
    naming the frame and the file when it is missing, unreadable or not the camera's size."""
    from PIL import Image

    try:
        with Image.open(path) as img:
            arr = np.asarray(img)
    except FileNotFoundError:
        raise FrameError(
            frame_token,
            "depth image is missing (needed to test the lights' visibility; a visible-fraction threshold of 0 skips the test)",
            path,
            "boxes",
        ) from None
    except OSError as exc:
        raise FrameError(frame_token, f"depth image cannot be read: {exc}", path, "boxes") from None
    if arr.ndim == 3:
        arr = arr[:, :, 0]  # gray written as 3 equal channels reads back the same (prepare_B2D.py takes channel 0)
    if arr.ndim != 2 or arr.shape != (height_px, width_px):
        raise FrameError(
            frame_token, f"depth image has shape {arr.shape}, expected ({height_px}, {width_px}) like its camera", path, "boxes"
        )
    return arr.astype(np.float32)


def visible_fraction(
    box_px: tuple[float, float, float, float], nearest_depth_m: float, depth_m: np.ndarray, margin_m: float = OCCLUSION_MARGIN_M
) -> float:
    """The share of a box's pixels (``(x0, y0, x1, y1)``, unclipped) that nothing nearer hides
    (see the module docstring)."""
    x0, y0, x1, y1 = box_px
    h, w = depth_m.shape
    nx = int(min(MAX_SAMPLES_PER_AXIS, max(2, np.ceil(x1 - x0))))
    ny = int(min(MAX_SAMPLES_PER_AXIS, max(2, np.ceil(y1 - y0))))
    # sample centres of an nx x ny grid of cells over the box
    us = x0 + (np.arange(nx) + 0.5) * (x1 - x0) / nx
    vs = y0 + (np.arange(ny) + 0.5) * (y1 - y0) / ny
    uu, vv = np.meshgrid(np.floor(us).astype(np.int64), np.floor(vs).astype(np.int64))
    inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    seen = np.zeros(uu.shape, dtype=bool)
    d = depth_m[vv[inside], uu[inside]]
    seen[inside] = d >= nearest_depth_m - margin_m
    return float(seen.mean())


def nearest_corner_depth(corners_cam: np.ndarray) -> Optional[float]:
    z = np.asarray(corners_cam)[:, 2]
    return float(z.min()) if z.size else None


__all__ = ["read_depth_png", "visible_fraction", "nearest_corner_depth", "OCCLUSION_MARGIN_M"]
