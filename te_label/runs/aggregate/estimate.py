"""One position per track from its observations (world frame), with its uncertainty.

An observation ``j`` is a point ``p_j`` on its viewing ray (origin ``o_j``, unit direction ``d_j``)
with a covariance that is ``sigma_along^2`` along the ray and ``sigma_perp^2`` across it (see
``AggregateConfig``); its information matrix is ``d d^T / sigma_along^2 + (I - d d^T) / sigma_perp^2``.
The position is the generalised least-squares point of a set of observations,
``X = (sum L_j)^-1 sum L_j p_j``, computed robustly (the worst offender beyond the chi-square gates
is dropped, one at a time, and the fit repeated):

- ``lidar-fused``: the LiDAR-supported observations only, each with its LiDAR depth; first the
  largest mutually consistent group of them (a wrong surface behind or in front of the element
  does not repeat across frames), then the fit;
- ``triangulated`` / ``mono-fused``: every observation's ray (the across-ray terms: the point
  closest to all rays) with its monocular depth as a weak prior along the ray (the along-ray
  terms); an outlying ray drops the observation, an outlying depth only its prior. It is
  ``triangulated`` when the supporting camera centers span ``min_baseline_m`` and the rays
  ``min_parallax_deg``, else ``mono-fused`` (a degenerate baseline: the prior decides the depth).

Without rays (calibration ``none``) every observation is isotropic with its along-ray sigma.
The covariance is ``(sum L_j)^-1`` scaled by the reduced chi-square when that exceeds 1.

Robustness to wrong observations (a wall or an occluder chosen in some frames): the LiDAR consensus
counts votes, one per LiDAR observation that agrees with the seed plus ``MONO_VOTE`` per monocular
observation whose depth along its ray agrees (``MONO_VOTE_CHI2``), precision only breaking ties,
so that a wrong surface with many points does not outweigh two frames that agree. A track whose
observations do not agree is flagged rather than trusted (``quality``):

- ``inconsistent``: the LiDAR observations the position rests on are no more than those it rejects
  (a tie between surfaces), or two thirds of at least ``MIN_MONO_CHECK`` monocular depths disagree
  with it (``outlier_along_chi2``);
- ``mono``: no LiDAR-supported observation (triangulated or mono-fused);
- ``single``: one observation; ``ok`` otherwise.

``error_bound_90_m`` is a 90% bound of the position's 3D error: ``1.645`` sigma along the worst axis
of the covariance, scaled per method and range bin (``BOUND_CALIBRATION``, measured on the
realistic sample), for an inconsistent track at least the distance to the rejected LiDAR
observations, and for a track without LiDAR at least the smallest single-frame bound of its
observations (the size prior's error is the same in every frame, it does not average out).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from te_label.runs.aggregate.config import AggregateConfig
from te_label.runs.aggregate.records import (
    METHOD_LIDAR,
    METHOD_MONO,
    METHOD_SINGLE,
    METHOD_TRIANGULATED,
    QUALITY_INCONSISTENT,
    QUALITY_MONO,
    QUALITY_OK,
    QUALITY_SINGLE,
)

MONO_VOTE = 0.5
MONO_VOTE_CHI2 = 3.84  # 1 dof, 95%: a monocular depth votes for a LiDAR point this close along its ray
MIN_MONO_CHECK = 3
Z90 = 1.645
RANGE_BINS_M = (15.0, 30.0, 60.0)
# (method, range bin of the mean observation range) -> factor on 1.645 sigma_max
# (the realistic sample, seed 1, 200 frames, robust fusion: lidar-fused tracks covered 89-92% at 1.0; the
# monocular tracks rest on their single-frame bounds, see estimate_track)
BOUND_CALIBRATION: dict[tuple[str, int], float] = {
    **{(m, b): 1.0 for m in (METHOD_LIDAR, METHOD_TRIANGULATED, METHOD_MONO, METHOD_SINGLE) for b in range(4)},
    (METHOD_LIDAR, 2): 1.05,
    (METHOD_LIDAR, 3): 1.08,
}


def _range_bin(range_m: float) -> int:
    return sum(range_m >= e for e in RANGE_BINS_M)


@dataclass(eq=False, slots=True)  # slots: a scene may hold a million of them
class Observation:
    """One element of one frame, in the world frame."""

    index: int  # position in the scene's observation list
    step: int  # the (frame, camera) step it was seen in
    frame_index: int
    te_index: int
    time_s: float
    kind: str
    class_id: int
    te_id: str
    p_world: np.ndarray  # single-frame center
    p_mono_world: np.ndarray  # the point at the monocular reference depth on the same ray
    origin_world: Optional[np.ndarray]  # camera center; None without a camera model
    dir_world: Optional[np.ndarray]  # unit ray; None without a camera model
    range_m: float
    is_lidar: bool
    sigma_perp_m: float
    sigma_along_m: float  # of p_world (LiDAR or mono)
    sigma_mono_m: float  # of p_mono_world
    sigma_assoc_along_m: float
    sigma_consensus_m: Optional[float] = None  # LiDAR: the along-ray sigma of the depth itself (sigma_along_m may be
    # widened where the lift found another plausible surface); the consensus compares depths with it
    error_bound_90_m: Optional[float] = None  # the single-frame element's own bound, where the lift stated one

    def info(self, along_sigma_m: float, use_ray: bool = True, use_prior: bool = True) -> np.ndarray:
        if self.dir_world is None:
            return np.eye(3) / along_sigma_m**2
        d = self.dir_world
        ddt = np.outer(d, d)
        out = np.zeros((3, 3))
        if use_prior:
            out += ddt / along_sigma_m**2
        if use_ray:
            out += (np.eye(3) - ddt) / self.sigma_perp_m**2
        return out

    @staticmethod
    def covs(obs: Sequence["Observation"], along_sigma_m: np.ndarray) -> np.ndarray:
        """``cov`` of many observations at once, (n, 3, 3), with their along-ray sigmas (n,)."""
        n = len(obs)
        out = np.empty((n, 3, 3))
        along2 = np.asarray(along_sigma_m, dtype=np.float64) ** 2
        has_ray = np.fromiter((o.dir_world is not None for o in obs), dtype=bool, count=n)
        eye = np.eye(3)
        out[~has_ray] = eye * along2[~has_ray, None, None]
        if has_ray.any():
            idx = np.flatnonzero(has_ray)
            d = np.array([obs[i].dir_world for i in idx], dtype=np.float64).reshape(-1, 3)
            perp2 = np.array([obs[i].sigma_perp_m for i in idx], dtype=np.float64) ** 2
            ddt = d[:, :, None] * d[:, None, :]
            out[idx] = ddt * along2[idx, None, None] + (eye - ddt) * perp2[:, None, None]
        return out

    @staticmethod
    def infos(obs: Sequence["Observation"], along_sigma_m: np.ndarray) -> np.ndarray:
        """``info`` (ray and prior terms) of many observations at once, (n, 3, 3)."""
        n = len(obs)
        out = np.empty((n, 3, 3))
        along2 = np.asarray(along_sigma_m, dtype=np.float64) ** 2
        has_ray = np.fromiter((o.dir_world is not None for o in obs), dtype=bool, count=n)
        eye = np.eye(3)
        out[~has_ray] = eye / along2[~has_ray, None, None]
        if has_ray.any():
            idx = np.flatnonzero(has_ray)
            d = np.array([obs[i].dir_world for i in idx], dtype=np.float64).reshape(-1, 3)
            perp2 = np.array([obs[i].sigma_perp_m for i in idx], dtype=np.float64) ** 2
            ddt = d[:, :, None] * d[:, None, :]
            out[idx] = ddt / along2[idx, None, None] + (eye - ddt) / perp2[:, None, None]
        return out

    def cov(self, along_sigma_m: float) -> np.ndarray:
        if self.dir_world is None:
            return np.eye(3) * along_sigma_m**2
        ddt = np.outer(self.dir_world, self.dir_world)
        return ddt * along_sigma_m**2 + (np.eye(3) - ddt) * self.sigma_perp_m**2


@dataclass(frozen=True, eq=False)
class Estimate:
    position_world_m: np.ndarray
    cov_m2: np.ndarray
    method: str
    supporting: tuple[int, ...]  # observation indices the position rests on
    outliers: tuple[int, ...]  # indices its robust fit rejected (the rest are unused: mono ones of a LiDAR fit)
    num_lidar_supporting: int
    uncertainty_m: float
    spread_m: Optional[float]
    residual_m: Optional[float]
    baseline_m: Optional[float]
    parallax_deg: Optional[float]
    quality: str = QUALITY_OK
    error_bound_90_m: float = 0.0


def _solve(info: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """X and its covariance from stacked information matrices (n, 3, 3) and points (n, 3)."""
    total = info.sum(axis=0)
    rhs = np.einsum("nij,nj->i", info, points)
    cov = np.linalg.pinv(total, hermitian=True)
    return cov @ rhs, cov


def _inflate(cov: np.ndarray, chi2: float, dof: int) -> np.ndarray:
    return cov * max(1.0, chi2 / dof) if dof > 0 else cov


def _sigma_max(cov: np.ndarray) -> float:
    return float(np.sqrt(max(np.linalg.eigvalsh(cov).max(), 0.0)))


def _fit_lidar(obs: Sequence[Observation], cfg: AggregateConfig) -> Optional[tuple[np.ndarray, np.ndarray, list[int], list[int]]]:
    lid = [o for o in obs if o.is_lidar]
    if not lid:
        return None
    pts = np.array([o.p_world for o in lid])
    covs = Observation.covs(lid, np.array([o.sigma_consensus_m or o.sigma_along_m for o in lid]))
    floor = np.eye(3) * cfg.assoc_floor_m**2 * 0.25
    # consensus: the observation with the most votes of mutually consistent observations (one per LiDAR
    # observation, MONO_VOTE per agreeing monocular depth), their precision breaking ties only
    w = np.array([1.0 / o.sigma_along_m**2 for o in lid])
    diff = pts[:, None, :] - pts[None, :, :]
    s = covs[:, None] + covs[None, :] + floor
    m2 = np.einsum("abi,abij,abj->ab", diff, np.linalg.inv(s), diff)
    agree = m2 < cfg.lidar_consensus_chi2
    mono = [o for o in obs if not o.is_lidar]
    votes = agree.sum(axis=1).astype(np.float64)
    if mono:
        votes += MONO_VOTE * _mono_agreement(pts, [o.sigma_along_m for o in lid], mono, MONO_VOTE_CHI2).sum(axis=1)
    support = votes + 1e-9 * (agree @ w) / max(float(w.sum()), 1e-300)
    seed = int(np.argmax(support))
    keep = list(np.nonzero(agree[seed])[0])
    info_all = Observation.infos(lid, np.array([o.sigma_along_m for o in lid]))  # once, not per robust iteration
    for _ in range(cfg.max_robust_iterations):
        info = info_all[keep]
        x, cov = _solve(info, pts[keep])
        r = pts[keep] - x
        m2_own = np.einsum("ni,nij,nj->n", r, info, r)
        worst = int(np.argmax(m2_own))
        if len(keep) > 1 and m2_own[worst] > cfg.gate_chi2:
            keep.pop(worst)
            continue
        chi2 = float(m2_own.sum())
        cov = _inflate(cov, chi2, 3 * len(keep) - 3)
        return x, cov, [lid[k].index for k in keep], [o.index for k, o in enumerate(lid) if k not in keep]
    raise RuntimeError("internal error: the LiDAR fit did not converge")


def _mono_agreement(points: np.ndarray, sigmas_m: Sequence[float], mono: Sequence[Observation], chi2: float) -> np.ndarray:
    """(len(points), len(mono)): whether each monocular depth agrees, along its ray, with each point."""
    pm = np.array([o.p_mono_world for o in mono])
    # the lift's own bound of a monocular element, where it stated one, is the honest spread of its depth
    sm = np.array([max(o.sigma_mono_m, (o.error_bound_90_m or 0.0) / Z90) for o in mono])
    d = np.array([o.dir_world if o.dir_world is not None else np.zeros(3) for o in mono])
    has_dir = np.array([o.dir_world is not None for o in mono])
    r = points[:, None, :] - pm[None, :, :]
    along = np.where(has_dir[None, :], np.einsum("aji,ji->aj", r, d), np.linalg.norm(r, axis=2))
    var = sm[None, :] ** 2 + np.asarray(sigmas_m, dtype=np.float64)[:, None] ** 2
    return along**2 / var < chi2


def _fit_rays(obs: Sequence[Observation], cfg: AggregateConfig) -> tuple[np.ndarray, np.ndarray, list[int], list[int]]:
    n = len(obs)
    has_dir = np.array([o.dir_world is not None for o in obs])
    d = np.array([o.dir_world if o.dir_world is not None else np.zeros(3) for o in obs])
    pts = np.array([o.p_mono_world for o in obs])
    s_perp = np.array([o.sigma_perp_m for o in obs])
    s_mono = np.array([o.sigma_mono_m for o in obs])
    ddt = np.einsum("ni,nj->nij", d, d)
    ddt[~has_dir] = np.eye(3)  # no ray: the prior is isotropic
    perp_proj = np.eye(3)[None] - ddt
    use_ray = has_dir.copy()
    use_prior = np.ones(n, dtype=bool)
    for _ in range(cfg.max_robust_iterations + 2 * n):
        info = (ddt * (use_prior / s_mono**2)[:, None, None]) + perp_proj * (use_ray / s_perp**2)[:, None, None]
        x, cov = _solve(info, pts)
        r = pts - x
        along = np.einsum("ni,ni->n", r, d)
        rr = np.einsum("ni,ni->n", r, r)
        along2 = np.where(has_dir, along**2, rr) / s_mono**2
        perp2 = np.where(has_dir, np.maximum(rr - along**2, 0.0), 0.0) / s_perp**2
        # worst offender, normalised by its gate; never the last two rays / the last prior
        cand_perp = np.where(use_ray & (perp2 > cfg.outlier_perp_chi2), perp2 / cfg.outlier_perp_chi2, 0.0)
        cand_along = np.where(use_prior & (along2 > cfg.outlier_along_chi2), along2 / cfg.outlier_along_chi2, 0.0)
        if use_ray.sum() <= 2:
            cand_perp[:] = 0.0
        if use_prior.sum() <= 1:
            cand_along[:] = 0.0
        if cand_perp.max(initial=0.0) == 0.0 and cand_along.max(initial=0.0) == 0.0:
            chi2 = float(perp2[use_ray].sum() + along2[use_prior].sum())
            dof = int(2 * use_ray.sum() + use_prior[has_dir].sum() + 3 * use_prior[~has_dir].sum()) - 3
            keep = use_ray | (~has_dir & use_prior)
            return (
                x,
                _inflate(cov, chi2, dof),
                [o.index for k, o in enumerate(obs) if keep[k]],
                [o.index for k, o in enumerate(obs) if not keep[k]],
            )
        if cand_perp.max() >= cand_along.max():
            k = int(np.argmax(cand_perp))
            use_ray[k] = False
            use_prior[k] = False  # a ray that misses is another element or a bad pose: drop it whole
        else:
            use_prior[int(np.argmax(cand_along))] = False
    raise RuntimeError("internal error: the ray fit did not converge")


def _geometry(obs: Sequence[Observation], x: np.ndarray) -> tuple[Optional[float], Optional[float], Optional[float]]:
    rays = [o for o in obs if o.dir_world is not None]
    if not rays:
        return None, None, None
    o_w = np.array([o.origin_world for o in rays])
    d_w = np.array([o.dir_world for o in rays])
    r = x - o_w
    along = np.einsum("ni,ni->n", r, d_w)
    perp = np.sqrt(np.maximum(np.einsum("ni,ni->n", r, r) - along**2, 0.0))
    residual = float(np.sqrt(np.mean(perp**2)))
    if len(rays) < 2:
        return residual, 0.0, 0.0
    baseline = float(np.max(np.linalg.norm(o_w[:, None] - o_w[None], axis=2)))
    cosines = np.clip(d_w @ d_w.T, -1.0, 1.0)
    parallax = float(np.degrees(np.arccos(cosines.min())))
    return residual, baseline, parallax


def estimate_track(obs: Sequence[Observation], cfg: AggregateConfig) -> Estimate:
    """The track's position, method and uncertainty (see the module docstring)."""
    if not obs:
        raise ValueError("a track needs at least one observation")
    if len(obs) == 1:
        o = obs[0]
        cov = o.cov(o.sigma_along_m)
        # the eigenvalues of a single observation's covariance are sigma_along^2 (along the ray) and
        # sigma_perp^2 (twice, across it), or sigma_along^2 thrice without a ray: no eigvalsh needed
        # (it was most of the cost of a scene of single-frame elements)
        sigma = o.sigma_along_m if o.dir_world is None else max(o.sigma_along_m, o.sigma_perp_m)
        bound = Z90 * sigma * BOUND_CALIBRATION[(METHOD_SINGLE, _range_bin(o.range_m))]
        return Estimate(
            o.p_world.copy(),
            cov,
            METHOD_SINGLE,
            (o.index,),
            (),
            int(o.is_lidar),
            sigma,
            None,
            None,
            None,
            None,
            QUALITY_SINGLE,
            bound,
        )
    by_index = {o.index: o for o in obs}
    lidar = _fit_lidar(obs, cfg)
    if lidar is not None:
        x, cov, supporting, outliers = lidar
        method = METHOD_LIDAR
    else:
        x, cov, supporting, outliers = _fit_rays(obs, cfg)
        method = METHOD_MONO
    sup = [by_index[i] for i in supporting]
    residual, baseline, parallax = _geometry(sup, x)
    if (
        method == METHOD_MONO
        and baseline is not None
        and len(sup) >= 2
        and baseline >= cfg.min_baseline_m
        and parallax >= cfg.min_parallax_deg
    ):
        method = METHOD_TRIANGULATED
    spread = float(np.sqrt(np.mean([np.sum((o.p_world - x) ** 2) for o in sup]))) if len(sup) > 1 else None
    quality, alternatives = _quality(obs, by_index, x, method, supporting, outliers, cfg)
    mean_range = float(np.mean([o.range_m for o in obs]))
    bound = Z90 * _sigma_max(cov) * BOUND_CALIBRATION[(method, _range_bin(mean_range))]
    for a in alternatives:
        bound = max(bound, a)
    if method != METHOD_LIDAR:
        # a monocular depth's error is mostly the element's size against the prior, the same in every frame:
        # it does not average out over the track, so the track is no better than its best single frame
        own = [o.error_bound_90_m for o in sup if o.error_bound_90_m is not None]
        if own:
            bound = max(bound, min(own))
    return Estimate(
        x,
        cov,
        method,
        tuple(supporting),
        tuple(outliers),
        sum(1 for o in sup if o.is_lidar),
        _sigma_max(cov),
        spread,
        residual,
        baseline,
        parallax,
        quality,
        float(bound),
    )


def _quality(
    obs: Sequence[Observation],
    by_index: dict,
    x: np.ndarray,
    method: str,
    supporting: Sequence[int],
    outliers: Sequence[int],
    cfg: AggregateConfig,
) -> tuple[str, list[float]]:
    """The track's quality flag (module docstring) and, when inconsistent, the distances to the rejected LiDAR points."""
    if method != METHOD_LIDAR:
        return QUALITY_MONO, []
    n_sup = sum(1 for i in supporting if by_index[i].is_lidar)
    rejected = [by_index[i] for i in outliers if by_index[i].is_lidar]
    mono = [o for o in obs if not o.is_lidar]
    inconsistent = bool(rejected) and len(rejected) >= n_sup
    if len(mono) >= MIN_MONO_CHECK:
        sigma = float(np.mean([by_index[i].sigma_along_m for i in supporting]))
        agree = _mono_agreement(x[None, :], [sigma], mono, cfg.outlier_along_chi2)[0]
        inconsistent |= bool(agree.mean() < 1.0 / 3.0)
    if not inconsistent:
        return QUALITY_OK, []
    return QUALITY_INCONSISTENT, [float(np.linalg.norm(o.p_world - x)) for o in rejected]


__all__ = ["Observation", "Estimate", "estimate_track"]
