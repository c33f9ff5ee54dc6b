"""Settings of the aggregation: the observation noise model, gates, and triangulation guards.

Every value is in the aggregate files' metadata (``te_label.aggregate``); a file written with other
settings is recomputed. Sigmas are 1-sigma, in metres unless named otherwise.

Noise model of one observation (ray length ``r`` = distance from the camera, ``f`` = focal length):

- across the viewing ray: ``sigma_perp = sqrt((r * sigma_px / f)^2 + pose_sigma_m^2)`` with
  ``sigma_px = pixel_sigma_px + pixel_sigma_box_frac * (long side of the box)`` (the box center's
  error grows with the box);
- along the ray, LiDAR-supported: ``(lidar_sigma_m + lidar_sigma_per_m * r) / sqrt(min(n, lidar_max_points))``
  with ``n`` the support points (quality: range and number of points), plus the pose error;
- along the ray, monocular: ``mono_sigma_rel * r`` (the weak prior of triangulation); in the robust fit a
  monocular element's own 90% bound where the lift stated one, and ``reference_sigma_rel * r`` for the
  reference depth of a LiDAR observation.

A detector's boxes are off by much the same for one element in every frame: ``box_bias_sigma_rel`` of
the box's long side (the run's ``fusion.box_center_sigma_rel``) is added across the ray to the
bound's covariance of a track as one shared error, not divided by its frames (the fit and the
association do not use it).

Association gates use the along-ray sigma ``max(own, assoc_depth_sigma_rel * r)`` (a monocular or a
wrong-surface LiDAR depth must not split a track; the perpendicular distance decides) and add
``assoc_floor_m`` in every direction. A view whose depth is far enough off to start a track of its
own anyway (an occluder's or a wall's LiDAR, a few metres to tens of metres out: its point then lies
off the other views' rays) rejoins its element's track by its ray alone (``rejoin_single_views``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field

from te_label.runs.aggregate.states import LightHMM


@dataclass(frozen=True)
class AggregateConfig:
    pixel_sigma_px: float = 1.0
    pixel_sigma_box_frac: float = 0.03
    pose_sigma_m: float = 0.05
    lidar_sigma_m: float = 0.05
    lidar_sigma_per_m: float = 0.003
    lidar_max_points: int = 9
    mono_sigma_rel: float = 0.15
    # the spread of a LiDAR observation's reference depth where the robust fit weighs or tests it (the lift states
    # no bound for it): the size prior's, 0.30 in log depth (real heads and signs are 0.6-2 m long)
    reference_sigma_rel: float = 0.30
    default_focal_px: float = 1000.0  # when no intrinsics are known (calibration none)
    assoc_depth_sigma_rel: float = 0.30
    assoc_floor_m: float = 0.2
    gate_chi2: float = 16.27  # 3 dof, 99.9 %: an observation joins a track below this Mahalanobis distance^2
    merge_chi2: float = 11.34  # 3 dof, 99 %: two tracks never seen together merge below this
    outlier_perp_chi2: float = 13.82  # 2 dof, 99.9 %: a ray this far off is not used
    outlier_along_chi2: float = 10.83  # 1 dof, 99.9 %: a depth this far off along its ray is not used
    # a view left in a track of its own whose ray passes through exactly one track of its kind (within
    # outlier_perp_chi2) not seen in its step joins that track: its depth was another surface's
    rejoin_single_views: bool = True
    # the share of a box's long side by which one element's boxes are off the same way in every frame (1 sigma,
    # across the ray): a detector's bias, which a track's frames do not average out; it widens the tracks' 90%
    # bounds only. aggregate_run takes the run's fusion.box_center_sigma_rel (the detector's whole centre error,
    # of which the built-in detector shares ~80% from frame to frame); 0 for annotated boxes
    box_bias_sigma_rel: float = 0.0
    lidar_consensus_chi2: float = 16.27  # two LiDAR-supported observations agree below this
    min_baseline_m: float = 1.0  # triangulation needs camera centers at least this far apart
    min_parallax_deg: float = 1.0  # and rays at least this angle apart
    max_robust_iterations: int = 50
    hmm: LightHMM = field(default_factory=LightHMM)

    def hashed(self) -> dict:
        d = dataclasses.asdict(self)
        if not d["box_bias_sigma_rel"]:  # added after aggregates existed: those without it keep their hash
            del d["box_bias_sigma_rel"]
        return json.loads(json.dumps(d, sort_keys=True))

    def config_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.hashed(), sort_keys=True).encode()).hexdigest()[:16]


__all__ = ["AggregateConfig"]
