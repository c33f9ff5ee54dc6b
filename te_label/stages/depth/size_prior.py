"""Size-prior depth: ``z = f * L / l_px`` from a physical size per class kind.

``L`` is the long side of the element's face (metres) and ``l_px`` the long side of its box
(pixels), with the focal length of that axis. The long side is used because a housing can be
mounted upright or sideways. Defaults: a traffic-light housing is 0.90 m long (three 200-300 mm
lamps with their frame), a road-sign face 0.75 m (regulatory discs are 600-900 mm). Accurate to
the spread of real sizes and to a pixel of box error (about 10% at a 10 px box).
"""

from __future__ import annotations

from typing import Sequence

from te_label.foundation.records import LIGHT, CameraView, Detection2D, Frame, te_class
from te_label.stages.depth import BoxDepth

DEFAULT_LIGHT_LONG_SIDE_M = 0.90
DEFAULT_SIGN_LONG_SIDE_M = 0.75


class SizePriorDepth:
    name = "size-prior"

    def __init__(
        self,
        light_long_side_m: float = DEFAULT_LIGHT_LONG_SIDE_M,
        sign_long_side_m: float = DEFAULT_SIGN_LONG_SIDE_M,
        **_: object,
    ) -> None:
        self.light_long_side_m = float(light_long_side_m)
        self.sign_long_side_m = float(sign_long_side_m)

    def depth_of(self, det: Detection2D, fx_px: float, fy_px: float) -> float:
        size_m = self.light_long_side_m if te_class(det.class_id).kind == LIGHT else self.sign_long_side_m
        w, h = det.box.width_px, det.box.height_px
        return fy_px * size_m / h if h >= w else fx_px * size_m / w

    def estimate(self, frame: Frame, view: CameraView, detections: Sequence[Detection2D]) -> list[BoxDepth]:
        cam = view.camera
        return [BoxDepth(self.depth_of(d, cam.fx_px, cam.fy_px)) for d in detections]
