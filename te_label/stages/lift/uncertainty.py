"""90% bounds of the 3D center error of single-frame elements (the ``robust`` fusion rule).

A bound is built from what the rule knows, then scaled by a calibration factor per depth source
and range bin (``CALIBRATION``), so that about 90% of true errors fall below it:

- **LiDAR depth**: the depth error of the chosen surface (the spread of its points over the
  square root of their number, and a floor ``LIDAR_FLOOR_M`` for the range noise and for the
  element's depth extent: housing, backplate, pole), along the viewing ray; the lateral error of
  the box center (``BOX_CENTER_SIGMA_PX``, and a detector's localisation error ``box_center_sigma_rel``
  of the box's long side: ``box_center_sigma_px``; the factors below were fitted on annotated boxes); at least the distance to any other plausible surface
  the rule could not rule out (``robust.AMBIGUITY_SCORE``); and, when the chosen surface lies
  outside the reference's own 90% interval, a share of the distance to the reference (the surface
  may be an occluder or a wall the reference does not explain);
- **monocular depth**: the reference's spread, ``z (exp(1.645 sigma) - 1)`` with the backend's
  ``reference_sigma_log`` (the upper side, the wider one), along the ray.

``CALIBRATION`` was fitted on the realistic sample (``te-label sample --realism realistic``, size-prior
reference, OpenLane-V2 boxes) at seed 1 x 200 frames and seeds 4-14 x 100 frames (1,300 frames),
disjoint from the samples docs/depth.md reports on (seeds 0, 2, 3 and 15-19), with
``scripts/fit_bound_calibration.py``: the 90th percentile of error over the uncalibrated bound, one
factor per depth source pooled over the range bins, and a bin's own factor only where it holds at
least 30 independent elements (distinct truth elements, not frames: one element's frames share its
size against the prior and its surface) and the pooled factor lies outside that bin's bootstrap 95%
interval. The monocular bound is the prior's relative spread, which does not depend on range, hence
one factor; beyond 60 m the monocular labels are those of size ratios nearer 1 (the depth is the true
one over the ratio: larger elements come out nearer), whose errors are smaller: that bin keeps its
own. The LiDAR bound's terms change with range (range noise, the other surfaces' distance, the share
of the reference's), and its bins differ: 15-30 m and 60 m+ have their own, 0-15 and 30-60 m the
pool's (their intervals hold it).
``te-label eval-3d`` prints the share of errors under the bound per source and range bin
(docs/depth.md has the figures). The factors are the sample's, not the world's: recalibrate on data
with truth before trusting them elsewhere.

The networks' ``reference_sigma_log`` (0.25, ``te_label.stages.depth.dense.DenseDepthBackend``) is
a stated assumption, not calibrated: no network's weights are available offline where te-label is
tested (the tests build a random transformers model, which measures nothing) and the sample has no
simulated network. ``te-label eval-depth`` measures a network's AbsRel against LiDAR on real data;
set the backend's value from it and refit ``CALIBRATION`` on data with truth.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Sequence

if TYPE_CHECKING:
    from te_label.stages.lift.robust import BoxContext

Z90 = 1.645  # the 90% quantile of |N(0, 1)| is 1.645
LIDAR_FLOOR_M = 0.03
BOX_CENTER_SIGMA_PX = 1.0
DISPUTE_SHARE = 0.5
RANGE_BINS_M = (15.0, 30.0, 60.0)  # by the element's depth: 0-15, 15-30, 30-60, 60+ m
# (source, range bin index) -> factor. Fitted on seed 1 x 200 and seeds 4-14 x 100 (see the module text): a source's
# pooled factor where a bin shows no clear difference from it, else the bin's own
CALIBRATION: dict[tuple[str, int], float] = {
    ("lidar", 0): 0.816,  # pooled with 30-60 m (183 elements, own 0.44, interval 0.31-1.00)
    ("lidar", 1): 0.591,  # own: 602 elements, interval 0.52-0.72
    ("lidar", 2): 0.816,  # pooled with 0-15 m (847 elements, own 0.855, interval 0.75-1.00)
    ("lidar", 3): 2.285,  # own: 402 elements, interval 2.00-2.42
    ("mono", 0): 0.927,  # pooled over 0-60 m (the prior's relative spread is range-independent)
    ("mono", 1): 0.927,
    ("mono", 2): 0.927,
    ("mono", 3): 0.521,  # own: 274 elements, interval 0.48-0.59 (size ratios nearer 1 there)
}


def range_bin(depth_m: float) -> int:
    for i, edge in enumerate(RANGE_BINS_M):
        if depth_m < edge:
            return i
    return len(RANGE_BINS_M)


def box_center_sigma_px(box_px: Sequence[float], sigma_rel: float = 0.0) -> float:
    """The box centre's 1-sigma error: ``BOX_CENTER_SIGMA_PX`` (an annotation's) and, in quadrature, ``sigma_rel``
    of the box's long side (a detector's localisation error grows with the box; ``eval-detect`` measures it)."""
    long_side = max(box_px[2] - box_px[0], box_px[3] - box_px[1])
    return math.hypot(BOX_CENTER_SIGMA_PX, sigma_rel * long_side)


def _lateral_m(depth_m: float, ctx: "BoxContext") -> float:
    return Z90 * ctx.center_sigma_px * depth_m / ctx.fx_px


def lidar_bound_m(
    depth_m: float, spread_m: float, num_points: int, alternatives_m: Sequence[float], reference_m: float, ctx: "BoxContext"
) -> float:
    along = Z90 * math.sqrt(spread_m * spread_m / max(num_points, 1) + LIDAR_FLOOR_M * LIDAR_FLOOR_M)
    for a in alternatives_m:
        along = max(along, abs(a - depth_m))
    r = math.log(depth_m / reference_m) / max(ctx.reference_sigma_log, 1e-3)
    if abs(r) > Z90:
        along = max(along, DISPUTE_SHARE * abs(depth_m - reference_m))
    b = math.hypot(along * ctx.ray_scale, _lateral_m(depth_m, ctx))
    return b * CALIBRATION[("lidar", range_bin(depth_m))]


def mono_bound_m(reference_m: float, ctx: "BoxContext") -> float:
    along = reference_m * (math.exp(Z90 * ctx.reference_sigma_log) - 1.0)
    b = math.hypot(along * ctx.ray_scale, _lateral_m(reference_m, ctx))
    return b * CALIBRATION[("mono", range_bin(reference_m))]
