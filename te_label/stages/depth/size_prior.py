"""Size-prior depth: ``z = f * L / l_px`` from a physical size per element kind.

The kind is the detection's (``Detection2D.element_kind``): the box source's where it gives one
(OpenLane-V2's per-element ``category``), else the class's, so an ``unknown`` detector box is a light.

``L`` is the long side of the element's face (metres) and ``l_px`` the long side of its box
(pixels), with the focal length of that axis. The long side is used because a housing can be
mounted upright or sideways. Defaults: a traffic-light housing is 0.90 m long (three 200-300 mm
lamps with their frame), a road-sign face 0.75 m (regulatory discs are 600-900 mm). Accurate to
the spread of real sizes and to a pixel of box error (about 10% at a 10 px box).

With lens distortion (``PinholeCamera.distortion``) a box is taken to be what it is on a raw image:
the bounding box of the element face's distorted outline. The face's rectangle in the ideal
(undistorted) image is solved for, so that its distorted outline has exactly that bounding box
(a fixed-point iteration on the box's edge midpoints, undistorted; converged to 1e-3 px in a few
steps), and its long side gives ``z = L / l`` in normalised coordinates (the pinhole formula when
there is no distortion). The box's pixel length alone would overestimate the depth by up to 16 %
towards the borders of a nuPlan-like image (k1 ~ -0.36), where barrel distortion shrinks elements.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np

from te_label.foundation.records import LIGHT, CameraView, Detection2D, Frame
from te_label.stages.depth import BoxDepth

if TYPE_CHECKING:
    from te_label.foundation.geometry import PinholeCamera

DEFAULT_LIGHT_LONG_SIDE_M = 0.90
DEFAULT_SIGN_LONG_SIDE_M = 0.75


class SizePriorDepth:
    name = "size-prior"
    # the reference's uncertainty (log-depth sigma) for the robust fusion rule: real heads and signs are
    # 0.6-2 m long (200 mm pedestrian heads to 4-lamp 300 mm heads with backplates; 600-1200 mm discs),
    # about +-30% around one prior, and a box is good to a pixel or two
    reference_sigma_log = 0.30

    def __init__(
        self,
        light_long_side_m: float = DEFAULT_LIGHT_LONG_SIDE_M,
        sign_long_side_m: float = DEFAULT_SIGN_LONG_SIDE_M,
        **_: object,
    ) -> None:
        self.light_long_side_m = float(light_long_side_m)
        self.sign_long_side_m = float(sign_long_side_m)

    def depth_of(self, det: Detection2D, fx_px: float, fy_px: float) -> float:
        size_m = self.light_long_side_m if det.element_kind == LIGHT else self.sign_long_side_m
        w, h = det.box.width_px, det.box.height_px
        return fy_px * size_m / h if h >= w else fx_px * size_m / w

    def estimate(self, frame: Frame, view: CameraView, detections: Sequence[Detection2D]) -> list[BoxDepth]:
        cam = view.camera
        if cam.distortion is None:
            return [BoxDepth(self.depth_of(d, cam.fx_px, cam.fy_px)) for d in detections]
        return [BoxDepth(self._depth_undistorted(d, cam)) for d in detections]

    def _depth_undistorted(self, det: Detection2D, cam: "PinholeCamera") -> float:
        size_m = self.light_long_side_m if det.element_kind == LIGHT else self.sign_long_side_m
        b = det.box
        x_left, y_top, x_right, y_bottom = ideal_face_rect(cam, (b.x_min_px, b.y_min_px, b.x_max_px, b.y_max_px))
        side = (y_bottom - y_top) if b.height_px >= b.width_px else (x_right - x_left)
        return float(size_m / side)


def _edge_midpoints_normalised(cam: "PinholeCamera", box_px: np.ndarray) -> np.ndarray:
    """(x_left, y_top, x_right, y_bottom) of a pixel box's edge midpoints, undistorted (normalised)."""
    x0, y0, x1, y1 = box_px
    cu, cv = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    n = cam.undistort_px(np.array([[x0, cv], [cu, y0], [x1, cv], [cu, y1]]))
    return np.array([n[0, 0], n[1, 1], n[2, 0], n[3, 1]])


def _distorted_bbox_px(cam: "PinholeCamera", rect: np.ndarray, samples: int = 33) -> np.ndarray:
    """The pixel bounding box of the distorted outline of a normalised rectangle (x_left, y_top, x_right, y_bottom)."""
    xl, yt, xr, yb = rect
    t = np.linspace(0.0, 1.0, samples)
    xs, ys = xl + (xr - xl) * t, yt + (yb - yt) * t
    x = np.concatenate([xs, xs, np.full(samples, xl), np.full(samples, xr)])
    y = np.concatenate([np.full(samples, yt), np.full(samples, yb), ys, ys])
    xd, yd = cam.distort_normalised(x, y)
    u, v = cam.fx_px * xd + cam.cx_px, cam.fy_px * yd + cam.cy_px
    return np.array([u.min(), v.min(), u.max(), v.max()])


def ideal_face_rect(
    cam: "PinholeCamera", box_px: tuple[float, float, float, float], max_iter: int = 10, tol_px: float = 1e-3
) -> tuple[float, float, float, float]:
    """The axis-aligned rectangle of the ideal image (normalised x_left, y_top, x_right, y_bottom) whose
    distorted outline has the bounding box ``box_px``. Written here: no library inverts a bounding box.
    Starts from the undistorted edge midpoints and moves each edge by the midpoint residual."""
    obs = np.asarray(box_px, dtype=np.float64)
    target = _edge_midpoints_normalised(cam, obs)
    rect = target.copy()
    if cam.distortion is None:
        return tuple(float(v) for v in rect)  # type: ignore[return-value]
    for _ in range(max_iter):
        bbox = _distorted_bbox_px(cam, rect)
        if np.abs(bbox - obs).max() < tol_px:
            break
        rect = rect + (target - _edge_midpoints_normalised(cam, bbox))
    return tuple(float(v) for v in rect)  # type: ignore[return-value]
