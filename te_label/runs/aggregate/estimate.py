"""One position per track from its observations (world frame), with its uncertainty.

Every observation ``j`` is a viewing ray (origin ``o_j``, unit direction ``d_j``: through the box
centre) plus, where the lift chose one, a LiDAR depth along it (the point ``p_j``) and, where the
lift had one, the monocular reference depth along it (the point ``m_j``). The position ``X`` is one
robust fit over all of them, three kinds of terms, each a chi-square:

- the ray: the distance of ``X`` from the ray, ``|(I - d d^T)(X - o)|^2 / sigma_perp^2`` (2 dof).
  Every observation has one, LiDAR or not, also one whose depth is wrong: the box centre is the
  element's wherever its depth came from, so where the camera moved across the element's
  bearing (parallax) the rays alone place it (triangulation) and tell a wrong surface from the
  element: a wall 3 m behind lies off the other frames' rays;
- the LiDAR depth: ``(d^T (X - p))^2 / sigma_lidar^2`` (1 dof), tested with the depth's own noise
  (``sigma_consensus_m``) and weighted in the fit with ``sigma_along_m`` (wider where the lift found
  another plausible surface in the box);
- the monocular depth: its offset along the ray, tested in log depth (the error is relative:
  ``(log(depth / reference) * reference / sigma_mono)^2``, a point behind the camera is out) and
  weighted in the fit as ``(d^T (X - m))^2 / sigma_mono^2``, with the prior's honest spread (a
  monocular element's own 90% bound where the lift stated one, ``reference_sigma_rel`` of the
  reference depth of a LiDAR observation). The monocular depths of one element
  share its error (the element's size against the prior), so together they count as one
  observation (their information is averaged, not summed); they enter the fit only where no LiDAR
  depth does, and otherwise vote (``MONO_WEIGHT``) between hypotheses.

Robust fit (RANSAC-like, with a truncated-quadratic cost, MSAC): the hypotheses are every LiDAR
point and the point of the rays and monocular depths (the worst offender beyond its gate dropped
one at a time); each is refined by iterating
"take the terms within their gates (``outlier_perp_chi2``, ``outlier_along_chi2``;
``MONO_VOTE_CHI2`` for the votes), solve the generalised least squares of those" until the sets no
longer change, and scored by ``sum min(chi2, gate)`` over all terms (an outlying term costs its
gate: a wrong depth costs ``outlier_along_chi2``, a missed ray ``outlier_perp_chi2``). The cheapest
wins among those that rest on a depth (LiDAR or monocular) or on three rays: two rays of
neighbouring elements always nearly cross somewhere. A LiDAR depth counts only while its ray holds; a ray that misses drops the whole observation
(another element, a bad pose); an outlying monocular depth drops only its prior.

The method: ``lidar-fused`` when LiDAR depths are among the terms, else ``triangulated`` when the
rays' camera centres span ``min_baseline_m`` and the rays ``min_parallax_deg``, else ``mono-fused``
(a degenerate baseline: the prior decides the depth). Without rays (calibration ``none``) every
depth term is isotropic (3 dof, gated at ``gate_chi2``). The covariance is the inverse of the
terms' information, scaled by the reduced chi-square when that exceeds 1.

A track whose observations do not agree is flagged rather than trusted (``quality``):

- ``inconsistent``: another hypothesis, away from the chosen position (``gate_chi2``), costs less
  than ``outlier_along_chi2`` more in its rays and LiDAR depths (the monocular votes may break
  such a tie but do not settle it), or two thirds of at least ``MIN_MONO_CHECK`` monocular depths
  disagree with a LiDAR-fused position (``outlier_along_chi2``);
- ``mono``: no LiDAR depth among the terms (triangulated or mono-fused);
- ``single``: one observation; ``ok`` otherwise.

``error_bound_90_m`` is a 90% bound of the position's 3D error: ``1.645`` sigma along the worst axis
of the covariance, scaled per method and range bin (``BOUND_CALIBRATION``, fitted on realistic samples
disjoint from the reported ones: one factor for lidar-fused tracks, 1.0 for the too few others), for
an inconsistent track at least the distance to each competing hypothesis plus that one's own 90%
spread (the rival may be the truth; flagged by the monocular depths: the distance to each rejected
LiDAR point), and for a mono-fused track at least the smallest single-frame bound of
its observations.

``missed``: the observations whose ray misses the position even with ``assoc_floor_m`` added to its
sigma (``outlier_perp_chi2``): another element's views, which ``scene`` splits off into tracks of
their own.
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

MONO_WEIGHT = 1.0  # the monocular depths' one vote: this times their mean truncated chi-square
MONO_VOTE_CHI2 = 3.84  # 1 dof, 95%: a monocular depth votes for a hypothesis this close along its ray
MIN_MONO_CHECK = 3
MAX_HYPOTHESES = 24  # LiDAR points tried as seeds (evenly spaced over the track when it has more)
MAX_REFINE_ITERATIONS = 12
RIDGE_PER_M2 = 1e-9  # keeps the normal equations regular where a hypothesis has too few terms (pulls to itself)
Z90 = 1.645
RANGE_BINS_M = (15.0, 30.0, 60.0)
# (method, range bin of the mean observation range) -> factor on 1.645 sigma_max. Fitted with
# scripts/fit_bound_calibration.py on the realistic sample at seed 1 x 200 and seeds 4-14 x 100 frames (robust fusion;
# disjoint from the samples docs/depth.md reports on), after CALIBRATION (the single-frame bounds feed the tracks'
# sigmas). Lidar-fused tracks: one factor pooled over the bins (1,052 independent elements): no bin's bootstrap 95%
# interval excludes it (per bin 0.72-1.10, intervals 0.58-1.08 beyond 60 m, 0.66-1.57 and 0.89-1.41 at 15-60 m).
# Triangulated and mono-fused tracks are too few there (under the 30 elements a factor needs) and keep 1.0
BOUND_CALIBRATION: dict[tuple[str, int], float] = {
    **{(m, b): 1.0 for m in (METHOD_TRIANGULATED, METHOD_MONO, METHOD_SINGLE) for b in range(4)},
    **{(METHOD_LIDAR, b): 1.02 for b in range(4)},
}


def range_bin(range_m: float) -> int:
    """The index of BOUND_CALIBRATION's range bin (0-15, 15-30, 30-60, 60+ m) of a range."""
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
    # widened where the lift found another plausible surface); the depth is tested with it
    error_bound_90_m: Optional[float] = None  # the single-frame element's own bound, where the lift stated one
    has_reference: bool = True  # p_mono_world is a monocular depth (False: the lift had none, e.g. backend none)
    # across the ray: the box centre's error that one element's boxes share from frame to frame (a detector's bias),
    # which a track's frames do not average out (AggregateConfig.box_bias_sigma_rel)
    sigma_box_bias_m: float = 0.0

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
            d = np.array([obs[i].dir_world for i in idx.tolist()], dtype=np.float64).reshape(-1, 3)
            perp2 = np.array([obs[i].sigma_perp_m for i in idx.tolist()], dtype=np.float64) ** 2
            ddt = d[:, :, None] * d[:, None, :]
            out[idx] = ddt * along2[idx, None, None] + (eye - ddt) * perp2[:, None, None]
        return out

    def cov(self, along_sigma_m: float) -> np.ndarray:
        if self.dir_world is None:
            return np.eye(3) * along_sigma_m**2
        ddt = np.outer(self.dir_world, self.dir_world)
        return ddt * along_sigma_m**2 + (np.eye(3) - ddt) * self.sigma_perp_m**2

    def mono_sigma_m(self) -> float:
        """The honest spread of the monocular depth: the lift's own bound of a monocular element, where stated."""
        if not self.is_lidar and self.error_bound_90_m is not None:
            return max(self.sigma_mono_m, self.error_bound_90_m / Z90)
        return self.sigma_mono_m


@dataclass(frozen=True, eq=False)
class Estimate:
    position_world_m: np.ndarray
    cov_m2: np.ndarray
    method: str
    supporting: tuple[int, ...]  # observation indices the position rests on (their ray, or depth without a ray)
    outliers: tuple[int, ...]  # indices whose ray or LiDAR depth the robust fit rejected (the rest are unused)
    num_lidar_supporting: int
    uncertainty_m: float
    spread_m: Optional[float]
    residual_m: Optional[float]
    baseline_m: Optional[float]
    parallax_deg: Optional[float]
    quality: str = QUALITY_OK
    error_bound_90_m: float = 0.0
    alternatives_m: tuple[float, ...] = ()  # inconsistent: how far the competing positions reach (see _quality)
    bound_raw_m: float = 0.0  # 1.645 sigma_max, before BOUND_CALIBRATION (scripts/fit_bound_calibration.py)
    bound_floor_m: float = 0.0  # what the bound is at least, whatever the calibration
    mean_range_m: float = 0.0  # of the observations: BOUND_CALIBRATION's range bin
    missed: tuple[int, ...] = ()  # rays that miss even with assoc_floor_m: another element's (scene.py splits them off)


def _sigma_max(cov: np.ndarray) -> float:
    return float(np.sqrt(max(np.linalg.eigvalsh(cov).max(), 0.0)))


@dataclass(frozen=True, eq=False)
class _Terms:
    """A track's observations stacked (n rows): rays, LiDAR depths, monocular depths."""

    o: np.ndarray  # (n, 3) camera centres (zero without a ray)
    d: np.ndarray  # (n, 3) unit rays (zero without a ray)
    has_dir: np.ndarray  # (n,)
    D: np.ndarray  # (n, 3, 3) d d^T (the depth terms' direction), I without a ray (isotropic)
    P: np.ndarray  # (n, 3, 3) I - d d^T (the ray term), zero without a ray
    s_perp: np.ndarray
    lidar: np.ndarray  # (n,) has a LiDAR depth
    p_l: np.ndarray
    s_l: np.ndarray  # the depth's own noise: its gate, cost and weight in the fit
    s_l_bound: np.ndarray  # its sigma in the bound's covariance (wider where the lift saw another plausible surface)
    has_ref: np.ndarray
    p_m: np.ndarray
    s_m: np.ndarray
    gate_l: np.ndarray  # per depth term: 1 dof along a ray, 3 dof without one
    gate_m: np.ndarray


def _reference_sigma_m(o: Observation, cfg: AggregateConfig) -> float:
    """The monocular depth's spread: a monocular element's own bound; a LiDAR observation's reference, the prior's."""
    if o.is_lidar:
        origin = o.origin_world if o.origin_world is not None else o.p_world - o.range_m * np.array([1.0, 0.0, 0.0])
        return max(o.sigma_mono_m, cfg.reference_sigma_rel * float(np.linalg.norm(o.p_mono_world - origin)))
    return o.mono_sigma_m()


def _terms(obs: Sequence[Observation], cfg: AggregateConfig) -> _Terms:
    has_dir = np.array([o.dir_world is not None for o in obs])
    d = np.array([o.dir_world if o.dir_world is not None else np.zeros(3) for o in obs])
    o_w = np.array([o.origin_world if o.origin_world is not None else np.zeros(3) for o in obs])
    ddt = np.einsum("ni,nj->nij", d, d)
    D = np.where(has_dir[:, None, None], ddt, np.eye(3)[None])
    P = np.where(has_dir[:, None, None], np.eye(3)[None] - ddt, 0.0)
    lidar = np.array([o.is_lidar for o in obs])
    return _Terms(
        o=o_w,
        d=d,
        has_dir=has_dir,
        D=D,
        P=P,
        s_perp=np.array([o.sigma_perp_m for o in obs]),
        lidar=lidar,
        p_l=np.array([o.p_world for o in obs]),
        s_l=np.array([(o.sigma_consensus_m or o.sigma_along_m) for o in obs]),
        s_l_bound=np.array([o.sigma_along_m for o in obs]),
        has_ref=np.array([o.has_reference for o in obs]),
        p_m=np.array([o.p_mono_world for o in obs]),
        s_m=np.array([_reference_sigma_m(o, cfg) for o in obs]),
        gate_l=np.where(has_dir, cfg.outlier_along_chi2, cfg.gate_chi2),
        gate_m=np.where(has_dir, MONO_VOTE_CHI2, cfg.gate_chi2),
    )


def _chi2(t: _Terms, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ray, LiDAR depth, monocular depth) chi-squares of hypotheses ``x`` (h, 3): each (h, n)."""
    r = x[:, None, :] - t.o[None]
    along = np.einsum("hni,ni->hn", r, t.d)
    ray = np.where(t.has_dir, np.maximum(np.einsum("hni,hni->hn", r, r) - along**2, 0.0), 0.0) / t.s_perp**2

    def depth(p: np.ndarray, s: np.ndarray) -> np.ndarray:
        q = x[:, None, :] - p[None]
        a = np.einsum("hni,ni->hn", q, t.d)
        return np.where(t.has_dir, a**2, np.einsum("hni,hni->hn", q, q)) / s**2

    # a monocular depth's error is relative (the element's size against the prior): tested in log depth, with the
    # relative spread s / depth (a point at a tenth of the reference depth is not "3 sigma" off, it is 8)
    ref_m = np.einsum("ni,ni->n", t.p_m - t.o, t.d)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_ratio = np.log(np.maximum(along, 1e-9) / np.maximum(ref_m, 1e-9))
        mono_log = np.where(along > 0, (log_ratio * ref_m / t.s_m) ** 2, np.inf)
    mono = np.where(t.has_dir & (ref_m > 0), mono_log, depth(t.p_m, t.s_m))
    return ray, depth(t.p_l, t.s_l), mono


@dataclass(frozen=True, eq=False)
class _Fit:
    x: np.ndarray  # (h, 3)
    info: np.ndarray  # (h, 3, 3)
    ray_in: np.ndarray  # (h, n) the ray is a term
    lid_in: np.ndarray  # the LiDAR depth is a term
    prior_in: np.ndarray  # the monocular depth is a term of the fit (only where no LiDAR depth is)
    cost: np.ndarray  # (h,) truncated chi-square of all terms
    cost_geometric: np.ndarray  # (h,) the same over rays and LiDAR depths only
    chi2_fit: np.ndarray  # (h,) chi-square of the fit's terms, as weighted in the fit


def _masks(t: _Terms, x: np.ndarray, cfg: AggregateConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ray, lid, mono = _chi2(t, x)
    holds = ~t.has_dir | (ray < cfg.outlier_perp_chi2)  # the ray holds (or there is none)
    ray_in = t.has_dir & holds
    lid_in = t.lidar & holds & (lid < t.gate_l)
    prior_gate = np.where(t.has_dir, cfg.outlier_along_chi2, cfg.gate_chi2)
    prior_in = t.has_ref & holds & (mono < prior_gate) & ~lid_in.any(axis=1, keepdims=True)
    return ray_in, lid_in, prior_in


def _weights(
    t: _Terms, ray_in: np.ndarray, lid_in: np.ndarray, prior_in: np.ndarray, s_l: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w_r = ray_in / t.s_perp**2
    w_l = lid_in / s_l**2
    n_prior = prior_in.sum(axis=1, keepdims=True)
    w_m = prior_in / t.s_m**2 / np.maximum(n_prior, 1)  # one element's monocular depths weigh as one
    return w_r, w_l, w_m


def _information(w_r: np.ndarray, w_depth: np.ndarray, t: _Terms) -> np.ndarray:
    return np.einsum("hn,nij->hij", w_r, t.P) + np.einsum("hn,nij->hij", w_depth, t.D)


def _solve(
    t: _Terms, x0: np.ndarray, ray_in: np.ndarray, lid_in: np.ndarray, prior_in: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The generalised least-squares points (h, 3) of each hypothesis' terms, and their information."""
    w_r, w_l, w_m = _weights(t, ray_in, lid_in, prior_in, t.s_l)
    info = _information(w_r, w_l + w_m, t)
    rhs = (
        np.einsum("hn,nij,nj->hi", w_r, t.P, t.o)
        + np.einsum("hn,nij,nj->hi", w_l, t.D, t.p_l)
        + np.einsum("hn,nij,nj->hi", w_m, t.D, t.p_m)
    )
    x = np.linalg.solve(info + RIDGE_PER_M2 * np.eye(3)[None], (rhs + RIDGE_PER_M2 * x0)[..., None])[..., 0]
    return x, info


def _robust_fit(t: _Terms, seeds: np.ndarray, cfg: AggregateConfig) -> _Fit:
    x = seeds.copy()
    masks = _masks(t, x, cfg)
    for _ in range(MAX_REFINE_ITERATIONS):
        x, info = _solve(t, x, *masks)
        new = _masks(t, x, cfg)
        if all(np.array_equal(a, b) for a, b in zip(masks, new)):
            break
        masks = new
    ray_in, lid_in, prior_in = masks
    x, info = _solve(t, x, *masks)
    ray, lid, mono = _chi2(t, x)
    geometric = np.where(t.has_dir, np.minimum(ray, cfg.outlier_perp_chi2), 0.0).sum(axis=1) + np.where(
        t.lidar, np.where(lid_in, np.minimum(lid, t.gate_l), t.gate_l), 0.0
    ).sum(axis=1)
    holds = ~t.has_dir | ray_in
    # the monocular depths share one error (the element's size against the prior): together they are one vote,
    # their mean truncated chi-square, which breaks a tie of rays and LiDAR depths but never outweighs one of them
    vote_terms = np.where(holds, np.minimum(mono, t.gate_m), t.gate_m)
    votes = MONO_WEIGHT * np.where(t.has_ref, vote_terms, 0.0).sum(axis=1) / max(int(t.has_ref.sum()), 1)
    # the fit's own chi-square (the monocular depths as one)
    mono_fit = np.where(prior_in, mono, 0.0).sum(axis=1) / np.maximum(prior_in.sum(axis=1), 1)
    chi2_fit = np.where(ray_in, ray, 0.0).sum(axis=1) + np.where(lid_in, lid, 0.0).sum(axis=1) + mono_fit
    return _Fit(x, info, ray_in, lid_in, prior_in, geometric + votes, geometric, chi2_fit)


def _seeds(obs: Sequence[Observation], t: _Terms, cfg: AggregateConfig) -> np.ndarray:
    """Every LiDAR point (at most ``MAX_HYPOTHESES``, evenly spaced) and the robust point of the rays and monocular depths."""
    lid = np.flatnonzero(t.lidar)
    if lid.size > MAX_HYPOTHESES:
        lid = lid[np.linspace(0, lid.size - 1, MAX_HYPOTHESES).round().astype(int)]
    return np.vstack([t.p_l[lid], _ray_seed(t, cfg)[None]])


def _ray_seed(t: _Terms, cfg: AggregateConfig) -> np.ndarray:
    """The rays and monocular depths without LiDAR, the worst offender beyond its gate dropped one at a time.

    Backward elimination, not one least-squares pass: one ray of a neighbouring element pulls the
    least-squares point of tight rays off all of them. Never the last two rays or the last prior.
    """
    ray_in = t.has_dir.copy()
    prior_in = t.has_ref.copy()
    none = np.zeros_like(ray_in)
    x = t.p_m.mean(axis=0)
    prior_gate = np.where(t.has_dir, cfg.outlier_along_chi2, cfg.gate_chi2)
    for _ in range(2 * len(ray_in) + 1):
        x = _solve(t, x[None], ray_in[None], none[None], prior_in[None])[0][0]
        ray, _, mono = _chi2(t, x[None])
        cand_ray = np.where(ray_in & (ray[0] > cfg.outlier_perp_chi2), ray[0] / cfg.outlier_perp_chi2, 0.0)
        cand_prior = np.where(prior_in & (mono[0] > prior_gate), mono[0] / prior_gate, 0.0)
        if ray_in.sum() <= 2:
            cand_ray[:] = 0.0
        if prior_in.sum() <= 1:
            cand_prior[:] = 0.0
        if cand_ray.max(initial=0.0) == 0.0 and cand_prior.max(initial=0.0) == 0.0:
            break
        if cand_ray.max() >= cand_prior.max():
            k = int(np.argmax(cand_ray))
            ray_in[k] = prior_in[k] = False  # a ray that misses is another element or a bad pose: drop it whole
        else:
            prior_in[int(np.argmax(cand_prior))] = False
    return x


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


def _single(o: Observation) -> Estimate:
    cov = o.cov(o.sigma_along_m)
    # the eigenvalues of a single observation's covariance are sigma_along^2 (along the ray) and
    # sigma_perp^2 (twice, across it), or sigma_along^2 thrice without a ray: no eigvalsh needed
    # (it was most of the cost of a scene of single-frame elements)
    sigma = o.sigma_along_m if o.dir_world is None else max(o.sigma_along_m, o.sigma_perp_m)
    bound = Z90 * sigma * BOUND_CALIBRATION[(METHOD_SINGLE, range_bin(o.range_m))]
    return Estimate(
        o.p_world.copy(), cov, METHOD_SINGLE, (o.index,), (), int(o.is_lidar), sigma,
        None, None, None, None, QUALITY_SINGLE, bound,
    )  # fmt: skip


def estimate_track(obs: Sequence[Observation], cfg: AggregateConfig) -> Estimate:
    """The track's position, method and uncertainty (see the module docstring)."""
    if not obs:
        raise ValueError("a track needs at least one observation")
    if len(obs) == 1:
        return _single(obs[0])
    t = _terms(obs, cfg)
    fit = _robust_fit(t, _seeds(obs, t, cfg), cfg)
    # a point needs a depth: a LiDAR depth, a monocular one, or rays enough to check their intersection (two rays
    # of neighbouring elements always nearly cross somewhere; a third must pass there too)
    placed = fit.lid_in.any(axis=1) | fit.prior_in.any(axis=1) | (fit.ray_in.sum(axis=1) >= 3)
    best = int(np.argmin(np.where(placed, fit.cost, np.inf))) if placed.any() else int(np.argmin(fit.cost))
    x = fit.x[best]
    ray_in, lid_in, prior_in = fit.ray_in[best], fit.lid_in[best], fit.prior_in[best]
    n_terms = int(2 * ray_in.sum() + np.where(t.has_dir, 1, 3)[lid_in].sum() + (1 if prior_in.any() else 0))
    # the position trusts each LiDAR depth's own noise; the covariance keeps the lift's doubt about an ambiguous
    # depth (another plausible surface in its box) unless the other frames' rays or depths pin the point anyway
    w_r, w_l, w_m = _weights(t, ray_in[None], lid_in[None], prior_in[None], t.s_l_bound)
    cov = np.linalg.pinv(_information(w_r, w_l + w_m, t)[0], hermitian=True)
    cov = cov * max(1.0, float(fit.chi2_fit[best]) / (n_terms - 3)) if n_terms > 3 else cov
    used = ray_in | lid_in | (~t.has_dir & prior_in)
    rejected = (t.has_dir & ~ray_in) | (t.lidar & ~lid_in) | (~t.has_dir & ~t.lidar & prior_in.any() & ~prior_in)
    supporting = [o.index for k, o in enumerate(obs) if used[k] and not rejected[k]]
    outliers = [o.index for k, o in enumerate(obs) if rejected[k]]
    method = METHOD_LIDAR if lid_in.any() else METHOD_MONO
    sup = [o for k, o in enumerate(obs) if used[k] and not rejected[k]]
    # the rays that hold, also of observations whose depth was rejected: the geometry that placed the point
    residual, baseline, parallax = _geometry([o for k, o in enumerate(obs) if ray_in[k]], x)
    if (
        method == METHOD_MONO
        and baseline is not None
        and int(ray_in.sum()) >= 2
        and baseline >= cfg.min_baseline_m
        and parallax >= cfg.min_parallax_deg
    ):
        method = METHOD_TRIANGULATED
    spread = float(np.sqrt(np.mean([np.sum((o.p_world - x) ** 2) for o in sup]))) if len(sup) > 1 else None
    quality, alternatives = _quality(obs, t, fit, best, cov, method, lid_in, cfg)
    mean_range = float(np.mean([o.range_m for o in obs]))
    cov_bound = cov + _shared_box_bias(obs, ray_in)
    raw = Z90 * _sigma_max(cov_bound)
    floor = max(alternatives, default=0.0)
    if method == METHOD_MONO:
        # no parallax: the depth is the prior's, whose error (the element's size against the prior) is the same in
        # every frame and does not average out: the track is no better than its best single frame
        own = [o.error_bound_90_m for o in sup if o.error_bound_90_m is not None]
        floor = max(floor, min(own, default=0.0))
    bound = max(raw * BOUND_CALIBRATION[(method, range_bin(mean_range))], floor)
    # a ray that misses beyond its gate even with the association floor added to its sigma: another element's
    # view (lights on one arm are 1.5 m apart), not the tail of this one's noise
    perp2_m2 = _chi2(t, x[None])[0][0] * t.s_perp**2
    missed = t.has_dir & ~ray_in & (perp2_m2 / (t.s_perp**2 + cfg.assoc_floor_m**2) > cfg.outlier_perp_chi2)
    return Estimate(
        x,
        cov,
        method,
        tuple(supporting),
        tuple(outliers),
        int(lid_in.sum()),
        _sigma_max(cov_bound),
        spread,
        residual,
        baseline,
        parallax,
        quality,
        float(bound),
        tuple(alternatives),
        raw,
        floor,
        mean_range,
        tuple(o.index for k, o in enumerate(obs) if missed[k]),
    )


def _shared_box_bias(obs: Sequence[Observation], ray_in: np.ndarray) -> np.ndarray:
    """The covariance of the box bias the rays that hold share: the mean of their across-ray bias variances
    (not divided by their number: one element's boxes are off the same way in every frame), zero without one."""
    rays = [o for k, o in enumerate(obs) if ray_in[k] and o.dir_world is not None and o.sigma_box_bias_m > 0]
    if not rays:
        return np.zeros((3, 3))
    d = np.array([o.dir_world for o in rays], dtype=np.float64)
    s2 = np.array([o.sigma_box_bias_m for o in rays]) ** 2
    return np.einsum("n,nij->ij", s2, np.eye(3)[None] - d[:, :, None] * d[:, None, :]) / len(rays)


def _quality(
    obs: Sequence[Observation],
    t: _Terms,
    fit: _Fit,
    best: int,
    cov: np.ndarray,
    method: str,
    lid_in: np.ndarray,
    cfg: AggregateConfig,
) -> tuple[str, list[float]]:
    """The track's quality flag (module docstring) and, when inconsistent, how far the competing positions reach."""
    if method != METHOD_LIDAR:
        return QUALITY_MONO, []
    x = fit.x[best]
    # competing hypotheses: away from the chosen position, and nearly as cheap in rays and LiDAR depths
    near = fit.cost_geometric - fit.cost_geometric[best] < cfg.outlier_along_chi2
    same = (
        (fit.ray_in == fit.ray_in[best]).all(axis=1)
        & (fit.lid_in == fit.lid_in[best]).all(axis=1)
        & (fit.prior_in == fit.prior_in[best]).all(axis=1)
    )  # refined to the same terms: the same point
    cand = np.flatnonzero(near & ~same)
    rivals: list[float] = []
    if cand.size:
        floor = np.eye(3) * cfg.assoc_floor_m**2 * 0.25
        covs = np.linalg.pinv(fit.info[np.append(cand, best)], hermitian=True)
        r = fit.x[cand] - x
        m2 = np.einsum("hi,hi->h", r, np.linalg.solve(covs[:-1] + covs[-1][None] + floor[None], r[..., None])[..., 0])
        spread = Z90 * np.sqrt(np.maximum(np.linalg.eigvalsh(covs[:-1])[:, -1], 0.0))
        # the rival may be the truth: the bound reaches past it by the rival's own 90% spread
        rivals = [float(np.linalg.norm(r[i]) + spread[i]) for i in np.flatnonzero(m2 > cfg.gate_chi2)]
    if rivals:
        return QUALITY_INCONSISTENT, sorted(set(round(v, 6) for v in rivals))
    mono = [k for k, o in enumerate(obs) if not o.is_lidar and t.has_ref[k]]
    if len(mono) >= MIN_MONO_CHECK:
        _, _, chi2_m = _chi2(t, x[None])
        agree = chi2_m[0, mono] < cfg.outlier_along_chi2
        if agree.mean() < 1.0 / 3.0:
            rejected = [k for k in range(len(obs)) if t.lidar[k] and not lid_in[k]]
            return QUALITY_INCONSISTENT, [float(np.linalg.norm(t.p_l[k] - x)) for k in rejected]
    return QUALITY_OK, []


__all__ = ["Observation", "Estimate", "estimate_track", "range_bin", "BOUND_CALIBRATION"]
