"""Vectorised ray casting against the sample's primitives (oriented boxes, discs, ground plane).

Rays are ``origin + t * dir`` with unit ``dir`` and ``t`` in metres. Functions return ``t`` of the
first entry into a primitive (``inf`` where a ray misses it, starts inside it, or hits it at
``t <= T_EPS_M``). Loops run over primitives, never over rays.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from te_label.sample.world import Primitive

T_EPS_M = 1e-4
NO_HIT = -1
GROUND_ID = -2


def ray_box_t(origins: np.ndarray, dirs: np.ndarray, center: np.ndarray, axes: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Entry distances of rays into an oriented box (slab test).

    ``axes`` is 3x3 with the box's local x, y, z axes as columns (``frame_R_box``), ``half`` its
    half sizes along them; origins (N, 3) or (3,), dirs (N, 3), all in the same frame.
    """
    o = (np.asarray(origins, dtype=np.float64) - center) @ axes
    d = np.asarray(dirs, dtype=np.float64) @ axes
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    t_near = np.max(np.minimum(t1, t2), axis=-1)
    t_far = np.min(np.maximum(t1, t2), axis=-1)
    hit = (t_far >= t_near) & (t_near > T_EPS_M)
    return np.where(hit, t_near, np.inf)


def ray_disc_t(origins: np.ndarray, dirs: np.ndarray, center: np.ndarray, normal: np.ndarray, radius: float) -> np.ndarray:
    """Hit distances of rays on a flat disc (either side)."""
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(dirs, dtype=np.float64)
    denom = d @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((center - o) @ normal) / denom
    p = o + d * t[:, None]
    r2 = np.sum((p - center) ** 2, axis=1)
    hit = (np.abs(denom) > 1e-12) & (t > T_EPS_M) & (r2 <= radius * radius)
    return np.where(hit, t, np.inf)


def ray_ground_t(origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Hit distances of rays on the ground plane z = 0 (from above)."""
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), np.asarray(dirs).shape)
    dz = np.asarray(dirs)[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[:, 2] / dz
    return np.where((dz < -1e-12) & (o[:, 2] > 0) & (t > T_EPS_M), t, np.inf)


class RayCaster:
    """First-hit caster over a fixed list of primitives (all in the same frame, e.g. world)."""

    def __init__(self, prims: Sequence["Primitive"]):
        self.prims = list(prims)
        self._groups = np.array([p.group for p in self.prims], dtype=np.int64)
        self._centers = np.array([p.center_world_m for p in self.prims]).reshape(-1, 3)
        self._radii = np.array([p.bounding_radius_m for p in self.prims])

    def cast(
        self,
        origins: np.ndarray,
        dirs: np.ndarray,
        max_range_m: float | np.ndarray = np.inf,
        exclude_group: Optional[np.ndarray] = None,
        with_ground: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """First hits of unit rays: distance (N,) (inf: none) and primitive id (N,).

        The id is the index into ``prims``, ``GROUND_ID`` for the ground or ``NO_HIT``. Hits
        beyond ``max_range_m`` (scalar or per ray) are ignored. ``exclude_group`` (N,) skips,
        per ray, the primitives of that paint group (-1: skip none).
        """
        dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        origins = np.asarray(origins, dtype=np.float64)
        n = dirs.shape[0]
        best_t = np.broadcast_to(np.asarray(max_range_m, dtype=np.float64), (n,)).copy()
        best_id = np.full(n, NO_HIT, dtype=np.int64)
        if with_ground:
            t = ray_ground_t(origins, dirs)
            m = t < best_t
            best_t[m] = t[m]
            best_id[m] = GROUND_ID
        per_ray_origin = origins.ndim == 2
        for pid, prim in enumerate(self.prims):
            # Bounding-sphere cull: only rays passing near the primitive are tested exactly.
            rel = self._centers[pid] - origins
            along = np.einsum("ij,ij->i", np.broadcast_to(rel, dirs.shape), dirs)
            dist2 = np.sum(np.broadcast_to(rel, dirs.shape) ** 2, axis=1) - along**2
            r = self._radii[pid]
            cand = (dist2 <= r * r) & (along > -r) & (along - r < best_t)
            if exclude_group is not None:
                cand &= exclude_group != self._groups[pid]
            idx = np.nonzero(cand)[0]
            if idx.size == 0:
                continue
            o = origins[idx] if per_ray_origin else origins
            t = prim.ray_t(o, dirs[idx])
            better = t < best_t[idx]
            best_t[idx[better]] = t[better]
            best_id[idx[better]] = pid
        best_t[best_id == NO_HIT] = np.inf
        return best_t, best_id
