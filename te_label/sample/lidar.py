"""Simulated LIDAR_TOP sweeps (32 beams x 1084 azimuth steps, first return, nuScenes layout).

The sweep is instantaneous at the LiDAR timestamp (no motion within the sweep). Rays that hit
nothing within ``LIDAR_MAX_RANGE_M`` are dropped, as are ``LIDAR_DROPOUT_RATE`` of the others at
random; ranges get Gaussian noise of ``LIDAR_RANGE_NOISE_M``. Points are float32 rows
``(x, y, z, intensity, ring)`` in the LiDAR frame (x right, y forward, z up), ring 0 = lowest beam.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from te_label.foundation.geometry import SE3
from te_label.sample.raycast import GROUND_ID, RayCaster
from te_label.sample.sensors import (
    LIDAR_AZIMUTH_STEPS,
    LIDAR_DROPOUT_RATE,
    LIDAR_MAX_RANGE_M,
    LIDAR_RANGE_NOISE_M,
    lidar_ray_dirs_lidar,
)
from te_label.sample.world import INTENSITY, LANE_LINE_Y_M, ROAD_HALF_WIDTH_M, SIDEWALK_OUTER_M, SceneWorld


@dataclass(frozen=True, eq=False)
class SimulatedSweep:
    points_lidar: np.ndarray  # (N, 5) float32: x, y, z, intensity, ring (LiDAR frame)
    prim_ids: np.ndarray  # (N,) the primitive each return hit (GROUND_ID for the ground)

    def to_bytes(self) -> bytes:
        return np.ascontiguousarray(self.points_lidar, dtype="<f4").tobytes()


def _ground_intensity(scene: SceneWorld, hits_world: np.ndarray) -> np.ndarray:
    road = scene.road_SE3_world.transform_points(hits_world)
    ay = np.abs(road[:, 1])
    base = np.full(len(road), INTENSITY["ground"])
    sidewalk = (ay > ROAD_HALF_WIDTH_M) & (ay <= SIDEWALK_OUTER_M)
    edge = np.abs(ay - (ROAD_HALF_WIDTH_M - 0.2)) < 0.08
    dash = (np.abs(ay - LANE_LINE_Y_M) < 0.07) & (np.mod(road[:, 0], 9.0) < 3.0)
    stop = np.zeros(len(road), dtype=bool)
    inter = scene.intersection
    if inter is not None:  # the cross street is asphalt; markings stop across it (as rendered)
        across = inter.contains_x(road[:, 0])
        sidewalk &= ~(across & inter.open_side(road[:, 1]))
        edge &= ~(across & inter.open_side(road[:, 1]))
        dash_x = np.floor(road[:, 0] / 9.0) * 9.0
        dash &= (dash_x + 3.0 <= inter.stop_x_m) | (dash_x >= inter.stop_x_m + inter.width_m)
        stop = (road[:, 0] >= inter.stop_x_m - 0.5) & (road[:, 0] <= inter.stop_x_m) & (ay <= LANE_LINE_Y_M)
    base[sidewalk] = INTENSITY["sidewalk"]
    base[edge | dash | stop] = INTENSITY["marking"]
    return base


def simulate_sweep(scene: SceneWorld, caster: RayCaster, world_SE3_lidar: SE3, rng: np.random.Generator) -> SimulatedSweep:
    """One sweep from the LiDAR pose ``world_SE3_lidar`` against the scene's primitives and ground."""
    dirs_lidar, ring = lidar_ray_dirs_lidar(rng.uniform(0.0, 2.0 * np.pi / LIDAR_AZIMUTH_STEPS))
    dirs_world = dirs_lidar @ world_SE3_lidar.rotation.T
    origin = world_SE3_lidar.translation
    t, pid = caster.cast(origin, dirs_world, LIDAR_MAX_RANGE_M)
    n = len(t)
    dropped = rng.random(n) < LIDAR_DROPOUT_RATE
    noise = rng.normal(0.0, LIDAR_RANGE_NOISE_M, n)
    gain = rng.uniform(0.75, 1.25, n)
    keep = np.isfinite(t) & ~dropped
    t, pid, ring, noise, gain = t[keep], pid[keep], ring[keep], noise[keep], gain[keep]
    d_l, d_w = dirs_lidar[keep], dirs_world[keep]

    base = np.empty(len(t))
    ground = pid == GROUND_ID
    base[ground] = _ground_intensity(scene, origin + d_w[ground] * t[ground, None])
    for p in scene.prims:
        m = pid == p.prim_id
        if not m.any():
            continue
        if p.kind == "sign":
            front = d_w[m] @ p.world_R_prim[:, 1] < 0.0
            base[m] = np.where(front, INTENSITY["sign"], INTENSITY["sign_back"])
        else:
            base[m] = INTENSITY[p.kind]
    intensity = np.clip(np.rint(base * gain), 0.0, 255.0)
    r = t + noise
    pts = np.empty((len(t), 5), dtype=np.float32)
    pts[:, :3] = d_l * r[:, None]
    pts[:, 3] = intensity
    pts[:, 4] = ring
    return SimulatedSweep(points_lidar=pts, prim_ids=pid)
