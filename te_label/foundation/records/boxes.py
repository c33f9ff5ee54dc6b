"""2D boxes and detections in image pixels."""

from __future__ import annotations

from dataclasses import dataclass
from math import isfinite
from typing import Optional

from te_label.foundation.records.classes import KINDS, te_class


class BoxError(ValueError):
    pass


@dataclass(frozen=True)
class Box2D:
    """Axis-aligned box in pixels; x to the right, y down, (0, 0) the top-left image corner."""

    x_min_px: float
    y_min_px: float
    x_max_px: float
    y_max_px: float

    @property
    def width_px(self) -> float:
        return self.x_max_px - self.x_min_px

    @property
    def height_px(self) -> float:
        return self.y_max_px - self.y_min_px

    @property
    def area_px2(self) -> float:
        return max(self.width_px, 0.0) * max(self.height_px, 0.0)

    @property
    def center_px(self) -> tuple[float, float]:
        return (0.5 * (self.x_min_px + self.x_max_px), 0.5 * (self.y_min_px + self.y_max_px))

    def validated(self, width_px: int, height_px: int, tolerance_px: float = 1.0) -> "Box2D":
        """This box clipped to the image, or BoxError when it is not finite, empty or outside."""
        x0, y0, x1, y1 = vals = (self.x_min_px, self.y_min_px, self.x_max_px, self.y_max_px)
        if not (isfinite(x0) and isfinite(y0) and isfinite(x1) and isfinite(y1)):
            raise BoxError(f"box {vals} is not finite")
        if x1 <= x0 or y1 <= y0:
            raise BoxError(f"box {vals} has zero area")
        t = tolerance_px
        if x0 < -t or y0 < -t or x1 > width_px + t or y1 > height_px + t:
            raise BoxError(f"box {vals} lies outside the {width_px}x{height_px} image")
        if x0 >= 0.0 and y0 >= 0.0 and x1 <= width_px and y1 <= height_px:
            return self  # inside already (the usual case): no new record per box and frame
        return Box2D(
            max(self.x_min_px, 0.0),
            max(self.y_min_px, 0.0),
            min(self.x_max_px, float(width_px)),
            min(self.y_max_px, float(height_px)),
        )


@dataclass(frozen=True)
class Detection2D:
    """A traffic element seen in one camera: from annotations (score 1) or a detector."""

    camera: str
    box: Box2D
    class_id: int
    score: float = 1.0
    te_id: Optional[str] = None
    # set by a box source for an annotated box kept as given but not to be lifted (e.g. box_zero_area,
    # box_outside_image): the labeller lists it under the frame's ``unlifted`` with this reason
    skip_reason: Optional[str] = None
    # the element's kind (traffic_light | road_sign) where its source says it, e.g. OpenLane-V2's per-element
    # ``category``; None: the class's kind (``te_class(class_id).kind``). A detector sets none: it only knows
    # the class, so its ``unknown`` (class 0) is a light.
    kind: Optional[str] = None

    def __post_init__(self) -> None:
        if self.kind is not None and self.kind not in KINDS:
            raise ValueError(f"detection kind {self.kind!r} is not one of {KINDS}")

    @property
    def element_kind(self) -> str:
        """The kind the lift uses (size prior, robust depth rule) and the row records: ``kind``, else the class's."""
        return self.kind if self.kind is not None else te_class(self.class_id).kind
