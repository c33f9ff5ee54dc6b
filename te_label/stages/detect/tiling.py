"""Tiled inference: overlapping windows at native resolution, merged with the whole-image pass.

Small, distant traffic elements (< 16 px) shrink below what the network resolves when a 1600-1920
px image is letterboxed to a smaller input. With ``detect.tile = T`` the detector also runs on
``T x T`` windows of the image (overlapping by ``tile_overlap`` px, the last one of each row and
column flush with the image edge), each at ``T * tile_zoom`` network pixels (``tile_zoom`` 1: the
image's own resolution), and the boxes of all windows and of the whole image are fused per class
by the TTA's fusion (weighted box fusion by default). A window's box that touches one of its
inner edges (an edge not on the image border) is cut by the window and dropped: the overlap lets a
neighbouring window (or the whole image) see that element whole.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from te_label.foundation.errors import ConfigError

EDGE_MARGIN_PX = 2.0  # a window box within this of an inner window edge is a cut box


@dataclass(frozen=True)
class Window:
    x0: int
    y0: int
    x1: int  # exclusive
    y1: int

    @property
    def width(self) -> int:
        return self.x1 - self.x0

    @property
    def height(self) -> int:
        return self.y1 - self.y0


def _starts(length: int, tile: int, overlap: int) -> list[int]:
    if length <= tile:
        return [0]
    step = tile - overlap
    starts = list(range(0, length - tile, step))
    starts.append(length - tile)
    return sorted(set(starts))


def tile_windows(width_px: int, height_px: int, tile_px: int, overlap_px: int) -> list[Window]:
    """The windows covering a ``width_px x height_px`` image (row-major)."""
    if tile_px < 32:
        raise ConfigError(f"detect tile must be >= 32 px, got {tile_px}")
    if not 0 <= overlap_px < tile_px:
        raise ConfigError(f"detect tile_overlap must lie in [0, tile), got {overlap_px} for tile {tile_px}")
    xs, ys = _starts(width_px, tile_px, overlap_px), _starts(height_px, tile_px, overlap_px)
    return [Window(x, y, min(x + tile_px, width_px), min(y + tile_px, height_px)) for y in ys for x in xs]


def uncut(xyxy: np.ndarray, window: Window, width_px: int, height_px: int, margin_px: float = EDGE_MARGIN_PX) -> np.ndarray:
    """(N,) bool: boxes (image pixels) not touching an inner edge of ``window``."""
    x0, y0, x1, y1 = (xyxy[:, k] for k in range(4))
    keep = np.ones(len(xyxy), dtype=bool)
    if window.x0 > 0:
        keep &= x0 > window.x0 + margin_px
    if window.y0 > 0:
        keep &= y0 > window.y0 + margin_px
    if window.x1 < width_px:
        keep &= x1 < window.x1 - margin_px
    if window.y1 < height_px:
        keep &= y1 < window.y1 - margin_px
    return keep


def windows_work(width_px: int, height_px: int, windows: Sequence[Window], tile_imgsz: int, full_imgsz: int) -> float:
    """Network pixels of the windows relative to the whole-image pass (the extra cost of tiling)."""
    full = full_imgsz * full_imgsz * min(width_px, height_px) / max(width_px, height_px)
    return len(windows) * tile_imgsz * tile_imgsz / full
