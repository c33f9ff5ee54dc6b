"""Aggregate one scene (nuScenes scene, NAVSIM log): observations, tracks, positions, light states.

Association runs over the scene's (frame, camera) steps in time order. At each step the step's
elements are matched to the scene's current tracks with one global assignment
(``scipy.optimize.linear_sum_assignment``) on the squared Mahalanobis distance between the
element's single-frame world point and the track's position, with covariance the track's plus the
element's association covariance (tight across the viewing ray, loose along it: the perpendicular
distance to the back-projected ray is what discriminates, also where the monocular depth is
poor) plus ``assoc_floor_m``; pairs of another kind (light vs sign) or beyond ``gate_chi2`` are
never matched, and unmatched elements start tracks. After the pass, tracks of one kind that were
never seen in the same step and whose positions agree (``merge_chi2``) are merged, and views whose
ray misses their track (``Estimate.missed``: another element's) are split off into tracks of their
own. Then each track's position is estimated (``estimate.estimate_track``), light states are smoothed
(``states.LightHMM``), and every element gets its track's position in its own frame.
"""

from __future__ import annotations

import heapq
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np
from scipy.spatial import cKDTree

from te_label.foundation.geometry import SE3
from te_label.foundation.records.classes import LIGHT
from te_label.runs.aggregate.calib import AdapterCalibration, CameraPose, SceneFit, pose_from_row
from te_label.runs.aggregate.config import AggregateConfig
from te_label.runs.aggregate.estimate import Estimate, Observation, estimate_track
from te_label.runs.aggregate.gating import TrackIndex, assign_sparse, budget_chunks
from te_label.runs.aggregate.records import (
    CALIB_NONE,
    FALLBACK_NO_POSE,
    FALLBACK_ONE_FRAME_SCENE,
    FALLBACK_SINGLE_OBSERVATION,
    LIGHT_STATES,
    METHOD_SINGLE,
    QUALITY_SINGLE,
    ROLE_OUTLIER,
    ROLE_SUPPORTING,
    ROLE_UNUSED,
    AggregatedTE,
    AggregateFrame,
)

_BIG = 1e12
_SINGLE_CFG = AggregateConfig()
_PAIR_BUDGET = 1 << 19  # candidate pairs formed at once by the association and the merge (memory, not results)


@dataclass
class AggregateStats:
    """Counts over the scenes aggregated in this call."""

    scenes: int = 0
    frames: int = 0
    observations: int = 0
    tracks: int = 0
    frame_fallback: Counter = field(default_factory=Counter)
    calibration: Counter = field(default_factory=Counter)  # frames with elements, by source
    methods: Counter = field(default_factory=Counter)  # observations by method
    track_methods: Counter = field(default_factory=Counter)
    outliers: int = 0  # observations not supporting their track's position
    merges: int = 0
    split_observations: int = 0  # observations whose ray missed their track's position, given tracks of their own
    rejoined: int = 0  # views alone in a track that joined the one track their ray passes through
    lights_smoothed: int = 0  # light observations whose smoothed state differs from the raw one
    # annotation ids: consecutive observations of a track with the same te_id; consecutive frames'
    # elements sharing a te_id that are in the same track
    track_pairs: int = 0
    track_pairs_same_id: int = 0
    id_pairs: int = 0
    id_pairs_same_track: int = 0

    def as_dict(self) -> dict:
        def ratio(a: int, b: int) -> Optional[float]:
            return round(a / b, 4) if b else None

        return {
            "scenes": self.scenes,
            "frames": self.frames,
            "observations": self.observations,
            "tracks": self.tracks,
            "frame_fallback": dict(sorted(self.frame_fallback.items())),
            "calibration": dict(sorted(self.calibration.items())),
            "methods": dict(sorted(self.methods.items())),
            "track_methods": dict(sorted(self.track_methods.items())),
            "outlier_observations": self.outliers,
            "track_merges": self.merges,
            "observations_split_off": self.split_observations,
            "single_views_rejoined": self.rejoined,
            "lights_changed_by_smoothing": self.lights_smoothed,
            "annotation_id_agreement": {
                "consecutive_track_pairs": self.track_pairs,
                "same_id_given_same_track": ratio(self.track_pairs_same_id, self.track_pairs),
                "consecutive_id_pairs": self.id_pairs,
                "same_track_given_same_id": ratio(self.id_pairs_same_track, self.id_pairs),
            },
        }


@dataclass(eq=False, slots=True)
class _Track:
    kind: str
    obs: list[Observation]
    steps: set[int]
    est: Optional[Estimate]  # None for a track of one observation: made when read (cheap, and not held)

    @property
    def estimate(self) -> Estimate:
        if self.est is not None:
            return self.est
        return estimate_track(self.obs, _SINGLE_CFG)  # one observation: the config is not used


def _vec(a: Any) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def _camera_time_us(row: Mapping[str, Any], camera: str) -> int:
    for c in row.get("cameras") or ():
        if c["camera"] == camera:
            return int(c["timestamp_us"])
    return int(row["timestamp_us"])


def _box_long_side_px(te: Mapping[str, Any]) -> float:
    b = te["box"]
    return float(max(b["x_max_px"] - b["x_min_px"], b["y_max_px"] - b["y_min_px"]))


def _sigmas(
    cfg: AggregateConfig, te: Mapping[str, Any], range_m: float, range_mono_m: float, fx_px: float
) -> tuple[float, float, float, bool]:
    """sigma_perp, sigma_along (of the single-frame point), sigma_mono (of the mono point), is_lidar."""
    sigma_px = cfg.pixel_sigma_px + cfg.pixel_sigma_box_frac * _box_long_side_px(te)
    perp = float(np.hypot(range_m * sigma_px / fx_px, cfg.pose_sigma_m))
    mono = float(np.hypot(cfg.mono_sigma_rel * range_mono_m, cfg.pose_sigma_m))
    n = int(te.get("num_support_points") or 0)
    is_lidar = te.get("depth_source") == "lidar" and n > 0
    if is_lidar:
        along = (cfg.lidar_sigma_m + cfg.lidar_sigma_per_m * range_m) / np.sqrt(min(n, cfg.lidar_max_points))
        along = float(np.hypot(along, cfg.pose_sigma_m))
        if te.get("depth_quality") == "lidar-ambiguous" and te.get("error_bound_90_m") is not None:
            along = max(along, float(te["error_bound_90_m"]) / 1.645)  # another surface was plausible
    else:
        along = float(np.hypot(cfg.mono_sigma_rel * range_m, cfg.pose_sigma_m))
    return perp, along, mono, is_lidar


def _observation(
    cfg: AggregateConfig,
    index: int,
    step: int,
    frame_index: int,
    te_index: int,
    te: Mapping[str, Any],
    time_s: float,
    pose: SE3,
    view: Optional[CameraPose],
) -> Observation:
    p_cam = np.asarray(te["center_cam_m"], dtype=np.float64)
    range_m = float(np.linalg.norm(p_cam))
    ref, depth = te.get("reference_depth_m"), float(te["depth_m"])
    has_reference = ref is not None and depth > 0 and bool(np.isfinite(ref)) and ref > 0
    p_mono_cam = p_cam * (float(ref) / depth) if has_reference else p_cam
    if view is not None:
        p_world = view.world_SE3_cam.transform_points(p_cam)
        p_mono = view.world_SE3_cam.transform_points(p_mono_cam)
        origin = view.world_SE3_cam.translation.copy()
        direction = view.world_SE3_cam.rotation @ (p_cam / range_m)
        fx = view.fx_px
    else:
        p_world = pose.transform_points(np.asarray(te["center_ego_m"], dtype=np.float64))
        p_mono = p_world  # no ray: the mono point cannot be placed apart from the single-frame one
        origin = direction = None
        fx = cfg.default_focal_px
    perp, along, mono, is_lidar = _sigmas(cfg, te, range_m, float(np.linalg.norm(p_mono_cam)), fx)
    plain = _sigmas(cfg, {**te, "depth_quality": None}, range_m, range_m, fx)[1] if is_lidar else None
    if view is None:
        mono = float(np.hypot(cfg.mono_sigma_rel * range_m, cfg.pose_sigma_m))
    return Observation(
        index=index,
        step=step,
        frame_index=frame_index,
        te_index=te_index,
        time_s=time_s,
        kind=te["kind"],
        class_id=int(te["class_id"]),
        te_id=str(te["te_id"]),
        p_world=p_world,
        p_mono_world=p_mono,
        origin_world=origin,
        dir_world=direction,
        range_m=range_m,
        is_lidar=is_lidar,
        sigma_perp_m=perp,
        sigma_along_m=along,
        sigma_mono_m=mono,
        sigma_assoc_along_m=max(along, cfg.assoc_depth_sigma_rel * range_m),
        sigma_consensus_m=plain,
        error_bound_90_m=float(te["error_bound_90_m"]) if te.get("error_bound_90_m") is not None else None,
        has_reference=has_reference and view is not None,
        sigma_box_bias_m=range_m * cfg.box_bias_sigma_rel * _box_long_side_px(te) / fx,
    )


def _mahalanobis2(r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """r^T S^-1 r for stacked residuals (n, 3) and covariances (n, 3, 3)."""
    return np.einsum("ni,ni->n", r, np.linalg.solve(s, r[..., None])[..., 0])


class _TrackTable:
    """The scene's tracks and, beside them, their positions, covariances and kinds as arrays.

    The arrays are updated in place when a track is created or re-estimated, and ``gating.TrackIndex``
    searches them with a k-d tree rebuilt only now and then, so a step costs its own elements (and
    the tracks that changed), not a Python pass and a new tree over every track (which made a long
    scene quadratic in its tracks).
    """

    def __init__(self, capacity: int) -> None:
        self.tracks: list[Optional[_Track]] = []
        self.x = np.empty((capacity, 3))
        self.c = np.empty((capacity, 3, 3))
        self.kind = np.empty(capacity, dtype=np.int8)
        self.index = TrackIndex()  # the radius search of the association over these positions

    def __len__(self) -> int:
        return len(self.tracks)

    def add(self, track: _Track, x: np.ndarray, c: np.ndarray, kind: int) -> None:
        t = len(self.tracks)
        self.tracks.append(track)
        self.x[t], self.c[t], self.kind[t] = x, c, kind
        self.index.changed(t, c)

    def add_many(self, tracks: Sequence[_Track], x: np.ndarray, c: np.ndarray, kind: np.ndarray) -> None:
        """``add`` of many at once (one numpy call, not one per track: a step may start 1,000,000)."""
        t, n = len(self.tracks), len(tracks)
        self.tracks.extend(tracks)
        self.x[t : t + n], self.c[t : t + n], self.kind[t : t + n] = x, c, kind
        self.index.added(t, c)

    def set(self, t: int, track: _Track) -> None:
        self.tracks[t] = track
        e = track.estimate  # once: a track of one observation computes it when read
        self.x[t], self.c[t] = e.position_world_m, e.cov_m2
        self.index.changed(t, self.c[t])


def _kind_codes(kinds: Sequence[str], codes: dict[str, int]) -> np.ndarray:
    return np.fromiter((codes.setdefault(k, len(codes)) for k in kinds), dtype=np.int8, count=len(kinds))


def _associate(observations: Sequence[Observation], cfg: AggregateConfig, stats: AggregateStats) -> list[_Track]:
    tracks = _split_missed(_merge(_associate_steps(observations, cfg), cfg, stats), cfg, stats)
    return _rejoin_single_views(tracks, cfg, stats) if cfg.rejoin_single_views else tracks


_REJOIN_PAIRS = 500_000  # (view, track) pairs tested at once: a few (pairs, 3) float64 arrays, ~50 MB


def _rejoin_single_views(tracks: list[_Track], cfg: AggregateConfig, stats: AggregateStats) -> list[_Track]:
    """Views alone in a track whose ray passes through exactly one established track join it.

    A view whose LiDAR depth is an occluder's or a wall's (the element's own returns hidden) puts its
    point metres to tens of metres along its ray from the element: seen from the other frames that
    point lies off their rays, so association (tight across the ray) leaves the view in a track of its
    own, and its label keeps the wrong depth with the tight bound of a LiDAR surface. Its ray is
    right (the box is), so: a view alone in its track, with a ray, joins a track of two or more views
    of its kind, not seen in its step, that lies ahead on its ray within ``outlier_perp_chi2`` (the
    perpendicular distance over the view's across-ray sigma, ``assoc_floor_m`` and the track's own
    spread that way) -- only where exactly one track passes (two elements on one ray: left alone) and
    only where the track's re-estimate keeps the ray (not ``missed``). The robust fit then rejects
    the wrong depth as the outlier it is, and the view gets the track's position.
    """
    established = [t for t in tracks if len(t.obs) >= 2]
    singles = [t for t in tracks if len(t.obs) == 1 and t.obs[0].dir_world is not None]
    if not established or not singles:
        return tracks
    x = np.array([t.estimate.position_world_m for t in established], dtype=np.float64)
    cov = np.array([t.estimate.cov_m2 for t in established], dtype=np.float64)
    kinds = np.array([t.kind for t in established])
    joined: dict[int, list[Observation]] = {}  # established index -> views that joined it
    gone: set[int] = set()  # id() of the single tracks that joined
    accepted: dict[int, tuple[list[Observation], Estimate]] = {}  # established index -> its observations and estimate
    step = max(1, _REJOIN_PAIRS // len(established))
    for lo in range(0, len(singles), step):
        chunk = singles[lo : lo + step]
        origin = np.array([t.obs[0].origin_world for t in chunk], dtype=np.float64)
        ray = np.array([t.obs[0].dir_world for t in chunk], dtype=np.float64)
        d = x[None, :, :] - origin[:, None, :]  # (singles, tracks, 3)
        along = np.einsum("stk,sk->st", d, ray)
        perp = d - along[:, :, None] * ray[:, None, :]
        perp2 = np.einsum("stk,stk->st", perp, perp)
        unit = perp / np.sqrt(np.maximum(perp2, 1e-18))[:, :, None]
        spread = np.einsum("stk,tkl,stl->st", unit, cov, unit)  # the track's variance across the ray
        sigma2 = np.array([t.obs[0].sigma_perp_m ** 2 for t in chunk])[:, None] + cfg.assoc_floor_m**2 + spread
        ok = (along > 0) & (perp2 / sigma2 < cfg.outlier_perp_chi2)
        ok &= kinds[None, :] == np.array([t.kind for t in chunk])[:, None]
        for i, t in enumerate(chunk):
            hits = np.flatnonzero(ok[i])
            if len(hits) != 1:
                continue  # no track on the ray, or two elements along it: which one is not clear
            k = int(hits[0])
            o = t.obs[0]
            target = established[k]
            views = joined.get(k, [])
            if o.step in target.steps or any(v.step == o.step for v in views):
                continue  # the element was seen in this step already: this view is another element
            obs = sorted(target.obs + views + [o], key=lambda v: v.index)
            est = estimate_track(obs, cfg)
            if o.index in est.missed:
                continue
            joined.setdefault(k, []).append(o)
            accepted[k] = (obs, est)  # the joined track as it stands: built from this at the end, not estimated again
            gone.add(id(t))
    if not joined:
        return tracks
    out = []
    index_of = {id(t): k for k, t in enumerate(established)}
    for t in tracks:
        if id(t) in gone:
            continue
        k = index_of.get(id(t))
        if k is not None and k in joined:
            obs, est = accepted[k]
            t = _Track(t.kind, obs, t.steps | {v.step for v in joined[k]}, est)
            stats.rejoined += len(joined[k])
        out.append(t)
    return out


def _associate_steps(observations: Sequence[Observation], cfg: AggregateConfig) -> _TrackTable:
    by_step: dict[int, list[Observation]] = {}
    for o in observations:
        by_step.setdefault(o.step, []).append(o)
    table = _TrackTable(len(observations))
    codes: dict[str, int] = {}
    floor = np.eye(3) * cfg.assoc_floor_m**2
    for step in sorted(by_step):
        obs = by_step[step]
        n_tracks = len(table)
        x_obs = np.array([o.p_world for o in obs], dtype=np.float64).reshape(-1, 3)
        kind_obs = _kind_codes([o.kind for o in obs], codes)
        matched: dict[int, int] = {}
        if n_tracks:
            x, c = table.x[:n_tracks], table.c[:n_tracks]
            # only the pairs a k-d tree finds within the gate's reach are tested (gating.py: none is lost)
            c_obs = Observation.covs(obs, np.array([o.sigma_assoc_along_m for o in obs]))
            # in chunks of elements, each at most _PAIR_BUDGET candidates, only the pairs that pass are kept:
            # where the association's along-ray sigma is large (30 % of the range) the gate's ball reaches far,
            # and a dense scene's candidates would not fit in memory at once
            none = np.zeros(0, dtype=np.int64)
            kept: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = [(none, none, np.zeros(0))]  # none may be found
            for ti, oj in table.index.pair_chunks(x, x_obs, c_obs, float(np.trace(floor)), cfg.gate_chi2, _PAIR_BUDGET):
                same = table.kind[ti] == kind_obs[oj]
                ti, oj = ti[same], oj[same]
                m2 = _mahalanobis2(x_obs[oj] - x[ti], c[ti] + c_obs[oj] + floor[None])
                ok = m2 < cfg.gate_chi2
                kept.append((ti[ok], oj[ok], m2[ok]))
            ti, oj, m2 = (np.concatenate(parts) for parts in zip(*kept))
            matched = assign_sparse(ti, oj, m2, n_tracks, len(obs), _BIG)
        new = [j for j in range(len(obs)) if j not in matched]
        c_new = Observation.covs([obs[j] for j in new], np.array([obs[j].sigma_along_m for j in new]))
        for j, t_idx in matched.items():
            t = table.tracks[t_idx]
            assert t is not None
            o = obs[j]
            t.obs.append(o)
            t.steps.add(step)
            t.est = estimate_track(t.obs, cfg)
            table.set(t_idx, t)
        # tracks of one observation: their estimates are made when read (estimate_track's single path)
        at = np.asarray(new, dtype=np.int64)
        table.add_many([_Track(obs[j].kind, [obs[j]], {step}, None) for j in new], x_obs[at], c_new, kind_obs[at])
    return table


def _split_missed(tracks: list[_Track], cfg: AggregateConfig, stats: AggregateStats) -> list[_Track]:
    """Observations whose ray misses their track's position belong to another element: tracks of their own.

    One pass: they are removed, the track re-estimated, and they are associated among themselves (the
    same gates, in time order), so that two views of a neighbouring element stay together.
    """
    out: list[_Track] = []
    missed: list[Observation] = []
    for t in tracks:
        if len(t.obs) < 2:  # one observation: its own ray holds (and its estimate is made only when read)
            out.append(t)
            continue
        drop = set(t.estimate.missed)
        if not drop or len(drop) >= len(t.obs):
            out.append(t)
            continue
        keep = [o for o in t.obs if o.index not in drop]
        missed += [o for o in t.obs if o.index in drop]
        out.append(_Track(t.kind, keep, {o.step for o in keep}, estimate_track(keep, cfg)))
    if missed:
        stats.split_observations += len(missed)
        out += _merge(_associate_steps(sorted(missed, key=lambda o: o.index), cfg), cfg, stats)
    return out


def _merge(table: _TrackTable, cfg: AggregateConfig, stats: AggregateStats) -> list[_Track]:
    """Merge tracks of one kind never seen in the same step whose positions agree, best pair first.

    The candidate pairs (k-d tree gating, then the exact test) are kept in a heap by their distance;
    after a merge only the merged track's pairs are new (its partner's and its own old ones are
    dropped as they are popped), so the pass costs its candidate pairs, not a fresh search over every
    track per merge. The merged track keeps the lower position of the two in the track order.
    """
    floor = np.eye(3) * cfg.assoc_floor_m**2
    floor_trace = float(np.trace(floor))
    n = len(table)
    if n < 2:
        return [t for t in table.tracks if t is not None]
    x, c, kind = table.x[:n], table.c[:n], table.kind[:n]
    # tracks seen in one step only (most, in a dense frame), and that step: two of them in the same step can
    # never merge, their pair is dropped before the distance test (a merged track has two steps or more)
    one_step = np.fromiter((len(t.steps) == 1 for t in table.tracks if t is not None), dtype=bool, count=n)
    step = np.fromiter((min(t.steps) for t in table.tracks if t is not None), dtype=np.int64, count=n)
    if one_step.all() and (step == step[0]).all():  # a scene of one step: nothing can merge
        return [t for t in table.tracks if t is not None]
    version = np.zeros(n, dtype=np.int64)
    max_trace = float(np.einsum("nii->n", c).max())
    heap: list[tuple[float, int, int, int, int]] = []

    def push(a_idx: np.ndarray, b_idx: np.ndarray) -> None:
        keep = (kind[a_idx] == kind[b_idx]) & ~(one_step[a_idx] & one_step[b_idx] & (step[a_idx] == step[b_idx]))
        a_idx, b_idx = a_idx[keep], b_idx[keep]
        if a_idx.size == 0:
            return
        m2 = _mahalanobis2(x[a_idx] - x[b_idx], c[a_idx] + c[b_idx] + floor[None])
        for k in np.flatnonzero(m2 < cfg.merge_chi2):
            a, b = int(a_idx[k]), int(b_idx[k])
            heapq.heappush(heap, (float(m2[k]), a, b, int(version[a]), int(version[b])))

    # the pairs (a < b) within the gate's reach (those of gating.gated_self_pairs), counted first: at most
    # _PAIR_BUDGET of them are formed at once (all, by query_pairs in C, where they fit; else in chunks of
    # tracks); only the pairs that pass enter the heap
    tree = cKDTree(x, copy_data=True)  # the positions before any merge (x changes in place)
    radius0 = float(np.sqrt(cfg.merge_chi2 * (2.0 * max_trace + floor_trace)))
    if (int(tree.count_neighbors(tree, radius0)) - n) // 2 <= _PAIR_BUDGET:  # the count holds self and both orders
        pairs = tree.query_pairs(r=radius0, output_type="ndarray").astype(np.int64).reshape(-1, 2)
        push(pairs[:, 0], pairs[:, 1])
    else:
        for lo, hi in budget_chunks(tree.query_ball_point(x, r=radius0, return_length=True), _PAIR_BUDGET):
            hits = tree.query_ball_point(x[lo:hi], r=radius0)
            a0 = np.repeat(np.arange(lo, hi), [len(h) for h in hits])
            b0 = np.fromiter((k for h in hits for k in h), dtype=np.int64, count=len(a0))
            later = b0 > a0
            push(a0[later], b0[later])
    moved: list[int] = []  # tracks whose position changed by a merge (not where the tree has them)
    while heap:
        _, a, b, va, vb = heapq.heappop(heap)
        ta, tb = table.tracks[a], table.tracks[b]
        if ta is None or tb is None or version[a] != va or version[b] != vb or ta.steps & tb.steps:
            continue
        keep_at, gone = min(a, b), max(a, b)
        obs = sorted(ta.obs + tb.obs, key=lambda o: o.index)
        merged = _Track(ta.kind, obs, ta.steps | tb.steps, estimate_track(obs, cfg))
        table.tracks[gone] = None
        table.set(keep_at, merged)
        version[keep_at] += 1
        version[gone] += 1
        one_step[keep_at] = False
        stats.merges += 1
        max_trace = max(max_trace, float(np.trace(c[keep_at])))
        # the merged track's candidates: tracks near its new position (the tree for those that never moved,
        # the moved ones directly), within the gate's reach
        radius = float(np.sqrt(cfg.merge_chi2 * (max_trace + float(np.trace(c[keep_at])) + floor_trace)))
        near = np.asarray(tree.query_ball_point(x[keep_at], r=radius), dtype=np.int64)
        if moved:
            mv = np.asarray(moved, dtype=np.int64)
            near = np.union1d(near, mv[np.linalg.norm(x[mv] - x[keep_at], axis=1) < radius])
        moved.append(keep_at)
        if len(moved) > max(256, n // 8):  # keep the direct search short: a fresh tree over the current positions
            tree, moved = cKDTree(x, copy_data=True), []
        near = near[(near != keep_at) & np.fromiter((table.tracks[i] is not None for i in near), dtype=bool, count=len(near))]
        if near.size:
            lo, hi = np.minimum(near, keep_at), np.maximum(near, keep_at)
            push(lo, hi)
    return [t for t in table.tracks if t is not None]


def _smooth(track: _Track, cfg: AggregateConfig) -> dict[int, int]:
    """Observation index -> smoothed class id."""
    obs = sorted(track.obs, key=lambda o: (o.time_s, o.index))
    if track.kind == LIGHT and all(0 <= o.class_id <= 3 for o in obs):
        path = cfg.hmm.viterbi([o.class_id for o in obs], [o.time_s for o in obs])
        return {o.index: s for o, s in zip(obs, path)}
    counts = Counter(o.class_id for o in obs)
    top = max(counts.values())
    majority = min(c for c, n in counts.items() if n == top)
    return {o.index: majority for o in obs}


def _single(
    te: Mapping[str, Any], cfg: AggregateConfig, fallback: Optional[str], track_id: Optional[int], pose: Optional[SE3]
) -> AggregatedTE:
    p_cam = np.asarray(te["center_cam_m"], dtype=np.float64)
    r = float(np.linalg.norm(p_cam))
    perp, along, _, is_lidar = _sigmas(cfg, te, r, r, cfg.default_focal_px)
    state = LIGHT_STATES.get(int(te["class_id"])) if te["kind"] == LIGHT else None
    world = None if pose is None else _vec(pose.transform_points(np.asarray(te["center_ego_m"], dtype=np.float64)))
    return AggregatedTE(
        te_id=str(te["te_id"]),
        camera=te["camera"],
        class_id=int(te["class_id"]),
        kind=te["kind"],
        track_id=track_id,
        method=METHOD_SINGLE,
        fallback=fallback,
        role=ROLE_SUPPORTING,
        center_cam_m=_vec(te["center_cam_m"]),
        center_ego_m=_vec(te["center_ego_m"]),
        center_lidar_m=None if te.get("center_lidar_m") is None else _vec(te["center_lidar_m"]),
        agg_center_cam_m=_vec(te["center_cam_m"]),
        agg_center_ego_m=_vec(te["center_ego_m"]),
        agg_center_lidar_m=None if te.get("center_lidar_m") is None else _vec(te["center_lidar_m"]),
        agg_center_world_m=world,
        uncertainty_m=max(perp, along),
        spread_m=None,
        residual_m=None,
        baseline_m=None,
        parallax_deg=None,
        num_observations=1,
        num_supporting=1,
        num_lidar_supporting=int(is_lidar),
        raw_state=state,
        smoothed_state=state,
        smoothed_class_id=int(te["class_id"]),
        error_bound_90_m=float(te["error_bound_90_m"]) if te.get("error_bound_90_m") is not None else 1.645 * max(perp, along),
        quality=QUALITY_SINGLE,
    )


def _frame(row: Mapping[str, Any], fallback: Optional[str], calibration: str, tes: Sequence[AggregatedTE]) -> AggregateFrame:
    return AggregateFrame(
        frame_token=row["frame_token"],
        dataset=row["dataset"],
        log=row["log"],
        scene=row["scene"],
        scene_token=row["scene_token"],
        timestamp_us=int(row["timestamp_us"]),
        status=row["status"],
        fallback=fallback,
        calibration=calibration,
        num_tes=len(tes),
        tes=tuple(tes),
    )


ElementHook = Callable[[str, str, Estimate], None]  # (frame_token, te_id, the track's estimate) of each element placed


def aggregate_scene(
    rows: Sequence[Mapping[str, Any]],
    cfg: AggregateConfig,
    calibration: Optional[AdapterCalibration],
    stats: AggregateStats,
    on_element: Optional[ElementHook] = None,
) -> list[AggregateFrame]:
    """The aggregate rows of one scene's frames rows (plain dicts as the shards hold them), in input order."""
    stats.scenes += 1
    stats.frames += len(rows)
    poses = [pose_from_row(r.get("world_SE3_ego")) for r in rows]
    posed = [k for k, p in enumerate(poses) if p is not None]
    out: dict[int, AggregateFrame] = {}
    for k, row in enumerate(rows):  # no pose: single-frame, flagged
        if poses[k] is None:
            tes = [_single(te, cfg, FALLBACK_NO_POSE, None, None) for te in row.get("tes") or ()]
            if tes:
                stats.frame_fallback[FALLBACK_NO_POSE] += 1
            out[k] = _frame(row, FALLBACK_NO_POSE if tes else None, CALIB_NONE, tes)
    if len(posed) == 1:  # one frame: nothing to aggregate over
        k = posed[0]
        tes = [_single(te, cfg, FALLBACK_ONE_FRAME_SCENE, i, poses[k]) for i, te in enumerate(rows[k].get("tes") or ())]
        if tes:
            stats.frame_fallback[FALLBACK_ONE_FRAME_SCENE] += 1
        out[k] = _frame(rows[k], FALLBACK_ONE_FRAME_SCENE if tes else None, CALIB_NONE, tes)
        posed = []
    views: dict[int, Optional[dict[str, CameraPose]]] = {}
    fit: Optional[SceneFit] = None
    observations: list[Observation] = []
    step_keys: list[tuple[int, int, str]] = []
    for k in posed:
        row = rows[k]
        if not row.get("tes"):
            views[k] = None
            continue
        v = calibration.views(row, poses[k]) if calibration is not None else None
        if v is None:
            if fit is None:
                fit = SceneFit([rows[i] for i in posed])
            v = fit.views(row, poses[k], cfg.default_focal_px)
        views[k] = v
        stats.calibration[next(iter(v.values())).source if v else CALIB_NONE] += 1
        for i, te in enumerate(row["tes"]):
            t_us = _camera_time_us(row, te["camera"])
            step_keys.append((t_us, k, te["camera"]))
            observations.append(
                _observation(cfg, len(observations), -1, k, i, te, t_us / 1e6, poses[k], v.get(te["camera"]) if v else None)
            )
    step_index = {key: s for s, key in enumerate(sorted(set(step_keys)))}
    for o, key in zip(observations, step_keys):
        o.step = step_index[key]
    tracks = _associate(observations, cfg, stats) if observations else []
    tracks.sort(key=lambda t: min((o.time_s, o.index) for o in t.obs))
    one_frame_tracks = sum(len(f.tes) for f in out.values() if f.fallback == FALLBACK_ONE_FRAME_SCENE)
    stats.tracks += len(tracks) + one_frame_tracks
    if one_frame_tracks:
        stats.track_methods[METHOD_SINGLE] += one_frame_tracks
    stats.observations += len(observations) + sum(len(f.tes) for f in out.values())
    assigned: dict[int, tuple[int, _Track, dict[int, int]]] = {}
    for tid, t in enumerate(tracks):
        smoothed = _smooth(t, cfg)
        stats.track_methods[t.estimate.method] += 1
        for o in t.obs:
            assigned[o.index] = (tid, t, smoothed)
        seq = sorted(t.obs, key=lambda o: (o.time_s, o.index))
        for a, b in zip(seq, seq[1:]):
            stats.track_pairs += 1
            stats.track_pairs_same_id += a.te_id == b.te_id
    _count_id_pairs(observations, assigned, posed, stats)
    by_frame: dict[int, list[Observation]] = {}
    for o in observations:
        by_frame.setdefault(o.frame_index, []).append(o)
    for k in posed:
        row = rows[k]
        v = views.get(k)
        tes = []
        for o in by_frame.get(k, []):
            te = row["tes"][o.te_index]
            tid, track, smoothed = assigned[o.index]
            tes.append(_element(te, o, tid, track, smoothed[o.index], poses[k], v.get(te["camera"]) if v else None))
            if on_element is not None:
                on_element(row["frame_token"], str(te["te_id"]), track.estimate)
            stats.methods[tes[-1].method] += 1
            stats.outliers += tes[-1].role == ROLE_OUTLIER
            stats.lights_smoothed += tes[-1].raw_state is not None and tes[-1].raw_state != tes[-1].smoothed_state
        calib = next(iter(v.values())).source if v else CALIB_NONE
        out[k] = _frame(row, None, calib, tes)
    for f in out.values():
        if f.fallback is not None:
            stats.methods[METHOD_SINGLE] += f.num_tes
    return [out[k] for k in range(len(rows))]


def _count_id_pairs(
    observations: Sequence[Observation], assigned: Mapping[int, tuple], posed: Sequence[int], stats: AggregateStats
) -> None:
    by_frame: dict[int, dict[str, Observation]] = {}
    for o in observations:
        by_frame.setdefault(o.frame_index, {})[o.te_id] = o
    frames = [k for k in posed if k in by_frame]
    for a, b in zip(frames, frames[1:]):
        for te_id, oa in by_frame[a].items():
            ob = by_frame[b].get(te_id)
            if ob is None or ob.kind != oa.kind:
                continue
            stats.id_pairs += 1
            stats.id_pairs_same_track += assigned[oa.index][0] == assigned[ob.index][0]


def _element(
    te: Mapping[str, Any],
    o: Observation,
    track_id: int,
    track: _Track,
    smoothed_class: int,
    pose: SE3,
    view: Optional[CameraPose],
) -> AggregatedTE:
    e = track.estimate
    light = te["kind"] == LIGHT and 0 <= int(te["class_id"]) <= 3
    if e.method == METHOD_SINGLE:
        agg_cam, agg_ego = _vec(te["center_cam_m"]), _vec(te["center_ego_m"])
        agg_lidar = None if te.get("center_lidar_m") is None else _vec(te["center_lidar_m"])
        world = _vec(o.p_world)
        fallback: Optional[str] = FALLBACK_SINGLE_OBSERVATION
    else:
        x = e.position_world_m
        world = _vec(x)
        if view is not None:
            agg_cam = _vec(view.world_SE3_cam.inverse().transform_points(x))
            agg_ego = _vec(view.ego_SE3_world.transform_points(x))
            agg_lidar = None if view.lidar_SE3_world is None else _vec(view.lidar_SE3_world.transform_points(x))
        else:
            agg_cam, agg_lidar = None, None
            agg_ego = _vec(pose.inverse().transform_points(x))
        fallback = None
    return AggregatedTE(
        te_id=str(te["te_id"]),
        camera=te["camera"],
        class_id=int(te["class_id"]),
        kind=te["kind"],
        track_id=track_id,
        method=e.method,
        fallback=fallback,
        role=ROLE_SUPPORTING if o.index in e.supporting else ROLE_OUTLIER if o.index in e.outliers else ROLE_UNUSED,
        center_cam_m=_vec(te["center_cam_m"]),
        center_ego_m=_vec(te["center_ego_m"]),
        center_lidar_m=None if te.get("center_lidar_m") is None else _vec(te["center_lidar_m"]),
        agg_center_cam_m=agg_cam,
        agg_center_ego_m=agg_ego,
        agg_center_lidar_m=agg_lidar,
        agg_center_world_m=world,
        uncertainty_m=float(e.uncertainty_m),
        spread_m=e.spread_m,
        residual_m=e.residual_m,
        baseline_m=e.baseline_m,
        parallax_deg=e.parallax_deg,
        num_observations=len(track.obs),
        num_supporting=len(e.supporting),
        num_lidar_supporting=e.num_lidar_supporting,
        raw_state=LIGHT_STATES[int(te["class_id"])] if light else None,
        smoothed_state=LIGHT_STATES[smoothed_class] if light else None,
        smoothed_class_id=int(smoothed_class),
        error_bound_90_m=_track_bound(e, te),
        quality=e.quality,
    )


def _track_bound(e: Estimate, te: Mapping[str, Any]) -> float:
    """The track's 90% bound; a track seen once keeps its single-frame bound where the lift stated one."""
    if e.method == METHOD_SINGLE and te.get("error_bound_90_m") is not None:
        return float(te["error_bound_90_m"])
    return float(e.error_bound_90_m)


__all__ = ["aggregate_scene", "AggregateStats", "ElementHook"]
