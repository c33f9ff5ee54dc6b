"""Aggregation is sub-quadratic in the elements of a scene (issue 19): k-d tree gating, bounded memory."""

from __future__ import annotations

import time
import tracemalloc

import numpy as np
import pytest

from te_label.runs.aggregate.config import AggregateConfig
from te_label.runs.aggregate.estimate import Observation
from te_label.runs.aggregate.gating import assign_sparse, gated_pairs
from te_label.runs.aggregate.scene import AggregateStats, _associate


def _observations(n: int, steps: int, seed: int = 0) -> list[Observation]:
    """``n`` elements on a 2 m grid 20-80 m ahead, each seen in every step with 5 cm noise (LiDAR-like)."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    grid = np.stack(np.meshgrid(np.arange(side) * 2.0, np.arange(side) * 2.0), -1).reshape(-1, 2)[:n]
    truth = np.column_stack([20.0 + grid[:, 0] % 60.0, grid[:, 1] - side, 5.0 + grid[:, 0] // 60.0])
    out = []
    for step in range(steps):
        origin = np.array([step * 1.0, 0.0, 1.5])
        for k, p in enumerate(truth):
            seen = p + rng.normal(0, 0.05, 3)
            d = (seen - origin) / np.linalg.norm(seen - origin)
            r = float(np.linalg.norm(seen - origin))
            out.append(
                Observation(
                    index=len(out), step=step, frame_index=step, te_index=k, time_s=0.5 * step,
                    kind="light" if k % 3 else "sign", class_id=1 if k % 3 else 8, te_id=f"e{k}",
                    p_world=seen, p_mono_world=seen + d * rng.normal(0, 2.0), origin_world=origin, dir_world=d,
                    range_m=r, is_lidar=True, sigma_perp_m=0.05, sigma_along_m=0.1, sigma_mono_m=0.1 * r,
                    sigma_assoc_along_m=0.1,
                )
            )  # fmt: skip
    return out


def test_five_thousand_elements_in_a_frame_under_2_s_and_500_mb():
    """The probe's case: one frame of 5,000 elements (main: 12.9 s and 2.5 GB, all pairs formed to merge)."""
    obs = _observations(5000, steps=1)
    t0 = time.perf_counter()
    tracks = _associate(obs, AggregateConfig(), AggregateStats())
    seconds = time.perf_counter() - t0
    tracemalloc.start()  # a second pass for the memory: tracing slows every allocation down
    _associate(obs, AggregateConfig(), AggregateStats())
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert seconds < 2.0, f"{seconds:.2f} s"
    assert peak < 500 * 2**20, f"{peak / 2**20:.0f} MiB"
    assert len(tracks) == 5000  # elements seen in one step are never merged


def test_elements_re_observed_are_associated_through_the_gate():
    """1,000 elements on a 2 m grid, seen in 3 steps: each becomes one track of its own 3 observations."""
    tracks = _associate(_observations(1000, steps=3), AggregateConfig(), AggregateStats())
    assert len(tracks) == 1000
    assert sorted(len(t.obs) for t in tracks) == [3] * 1000
    assert all(len({o.te_index for o in t.obs}) == 1 for t in tracks)


def test_gating_keeps_every_pair_the_dense_gate_accepts():
    rng = np.random.default_rng(1)
    x_a, x_b = rng.uniform(0, 20, (300, 3)), rng.uniform(0, 20, (200, 3))

    def covs(n):
        m = rng.normal(0, 0.6, (n, 3, 3))
        return m @ m.transpose(0, 2, 1) + 0.01 * np.eye(3)

    c_a, c_b = covs(300), covs(200)
    floor = np.eye(3) * 0.25
    chi2 = 11.34
    s = c_a[:, None] + c_b[None] + floor
    r = x_b[None] - x_a[:, None]
    m2 = np.einsum("abi,abi->ab", r, np.linalg.solve(s, r[..., None])[..., 0])
    dense = set(zip(*np.nonzero(m2 < chi2)))
    i, j = gated_pairs(x_a, c_a, x_b, c_b, float(np.trace(floor)), chi2)
    assert dense and dense <= set(zip(i.tolist(), j.tolist()))
    assert len(i) < 300 * 200 / 2  # and it is a real gate, not every pair


def test_sparse_assignment_equals_the_dense_one():
    from scipy.optimize import linear_sum_assignment

    rng = np.random.default_rng(2)
    for _ in range(20):
        cost = np.where(rng.random((12, 9)) < 0.25, rng.random((12, 9)), 1e12)
        rows, cols = np.nonzero(cost < 1e12)
        sparse = assign_sparse(rows, cols, cost[rows, cols], 12, 9, 1e12)
        rr, cc = linear_sum_assignment(cost)
        dense = {int(c): int(r) for r, c in zip(rr, cc) if cost[r, c] < 1e12}
        assert sum(cost[r, c] for c, r in sparse.items()) == pytest.approx(sum(cost[r, c] for c, r in dense.items()))
        assert len(sparse) == len(dense)


def _merge_one_at_a_time(tracks, cfg):
    """The merge as it was: a fresh k-d tree search over every track per merge (the reference)."""
    from te_label.runs.aggregate.estimate import estimate_track
    from te_label.runs.aggregate.gating import gated_self_pairs
    from te_label.runs.aggregate.scene import _mahalanobis2

    floor = np.eye(3) * cfg.assoc_floor_m**2
    tracks = [list(t) for t in tracks]  # [obs, steps]
    est = [estimate_track(t[0], cfg) for t in tracks]
    while len(tracks) > 1:
        x = np.array([e.position_world_m for e in est])
        c = np.array([e.cov_m2 for e in est])
        a_idx, b_idx = gated_self_pairs(x, c, float(np.trace(floor)), cfg.merge_chi2)
        kinds = np.array([t[0][0].kind for t in tracks])
        keep = kinds[a_idx] == kinds[b_idx]
        a_idx, b_idx = a_idx[keep], b_idx[keep]
        if a_idx.size == 0:
            break
        m2 = _mahalanobis2(x[a_idx] - x[b_idx], c[a_idx] + c[b_idx] + floor[None])
        best = None
        for k in np.argsort(m2):
            if m2[k] >= cfg.merge_chi2:
                break
            if not tracks[a_idx[k]][1] & tracks[b_idx[k]][1]:
                best = (int(a_idx[k]), int(b_idx[k]))
                break
        if best is None:
            break
        a, b = best
        obs = sorted(tracks[a][0] + tracks[b][0], key=lambda o: o.index)
        tracks[a] = [obs, tracks[a][1] | tracks[b][1]]
        est[a] = estimate_track(obs, cfg)
        del tracks[b], est[b]
    return [tuple(o.index for o in t[0]) for t in tracks]


@pytest.mark.parametrize("seed,budget", [(0, None), (1, None), (2, None), (3, None), (0, 64), (1, 64)])
def test_heap_merge_equals_the_one_at_a_time_merge(seed, budget, monkeypatch):
    """Tracks that the association left apart (each seen once, in its own step, 0.3 m noise on a 2 m grid):
    the heap-ordered merge makes exactly the merges of the old search-per-merge loop, in the same order;
    also where its first candidate pairs are formed in chunks of at most 64 (``budget``, not the default
    ``_PAIR_BUDGET``: a few tracks per chunk)."""
    from te_label.runs.aggregate import scene
    from te_label.runs.aggregate.scene import _merge, _Track, _TrackTable

    if budget is not None:
        monkeypatch.setattr(scene, "_PAIR_BUDGET", budget)

    cfg = AggregateConfig()
    obs = _observations(150, steps=4, seed=seed)
    rng = np.random.default_rng(seed)
    for o in obs:
        o.p_world = o.p_world + rng.normal(0, 0.3, 3)  # noisier than the gate's floor: some merge, some not
    rng.shuffle(obs)
    for k, o in enumerate(obs):
        o.step = k  # every observation its own step: none is excluded from merging by sharing one
    table = _TrackTable(len(obs))
    codes: dict[str, int] = {}
    for o in obs:
        table.add(_Track(o.kind, [o], {o.step}, None), o.p_world, o.cov(o.sigma_along_m), codes.setdefault(o.kind, len(codes)))
    stats = AggregateStats()
    got = [tuple(o.index for o in t.obs) for t in _merge(table, cfg, stats)]
    want = _merge_one_at_a_time([([o], {o.step}) for o in obs], cfg)
    assert stats.merges > 50 and got == want


@pytest.mark.slow
def test_a_hundred_thousand_elements_in_a_frame_bounded_time_and_memory():
    """100,000 elements in one frame (the 1,000,000 of the probe run in ``make bench-aggregate``):
    the association's own allocations stay under 250 MB (1.3 KB per element) and it takes seconds."""
    obs = _observations(100_000, steps=1)
    tracemalloc.start()
    t0 = time.process_time()
    tracks = _associate(obs, AggregateConfig(), AggregateStats())
    cpu_s = time.process_time() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert len(tracks) == 100_000
    assert peak < 250 * 2**20, f"{peak / 2**20:.0f} MiB"
    assert cpu_s < 30.0, f"{cpu_s:.1f} s CPU (traced)"


def test_track_index_gives_every_pair_the_dense_gate_accepts_as_tracks_change():
    """The incremental search (a snapshot tree plus the changed tracks) against the dense gate, over
    steps that add tracks and move some: no pair the gate accepts is ever missing."""
    from te_label.runs.aggregate.gating import TrackIndex

    rng = np.random.default_rng(5)
    floor, chi2 = np.eye(3) * 0.04, 16.27
    index = TrackIndex()
    x = np.empty((0, 3))
    c = np.empty((0, 3, 3))
    for step in range(60):
        new = rng.uniform(0, 30, (rng.integers(5, 60), 3))
        m = rng.normal(0, 0.3, (len(new), 3, 3))
        new_c = m @ m.transpose(0, 2, 1) + 0.01 * np.eye(3)
        if len(x):
            x_b, c_b = rng.uniform(0, 30, (40, 3)), new_c[:1].repeat(40, 0)
            i, j = index.pairs(x, x_b, c_b, float(np.trace(floor)), chi2)
            s = c[:, None] + c_b[None] + floor
            r = x_b[None] - x[:, None]
            m2 = np.einsum("abi,abi->ab", r, np.linalg.solve(s, r[..., None])[..., 0])
            dense = set(zip(*np.nonzero(m2 < chi2)))
            got = list(zip(i.tolist(), j.tolist()))
            assert dense <= set(got) and len(got) == len(set(got)), step  # a superset, no pair twice
            moved = rng.choice(len(x), min(len(x), 30), replace=False)
            x[moved] += rng.normal(0, 2.0, (len(moved), 3))  # re-estimated tracks move
            for t in moved:
                index.changed(int(t), c[t])
        for k in range(len(new)):
            index.changed(len(x) + k, new_c[k])
        x, c = np.concatenate([x, new]), np.concatenate([c, new_c])


@pytest.mark.parametrize("seed", range(2))
def test_association_in_chunks_gives_the_same_tracks(seed, monkeypatch):
    """The association forms its candidate pairs in chunks of at most ``_PAIR_BUDGET`` (memory): with a
    budget of 64 pairs (a chunk per element or few) the tracks and their observations are those of one
    chunk. The scene is a dense one whose gate reaches far (the association's along-ray sigma at 30 %
    of the range, as a monocular depth gives it), seen in 3 steps with 0.3 m noise."""
    from te_label.runs.aggregate import scene

    obs = _observations(400, steps=3, seed=seed)
    rng = np.random.default_rng(seed)
    for o in obs:
        o.sigma_assoc_along_m = 0.3 * o.range_m
        o.p_world = o.p_world + rng.normal(0, 0.3, 3)

    def run(budget: int) -> list[tuple[int, ...]]:
        monkeypatch.setattr(scene, "_PAIR_BUDGET", budget)
        return sorted(tuple(o.index for o in t.obs) for t in _associate(obs, AggregateConfig(), AggregateStats()))

    whole = run(1 << 40)
    assert run(64) == whole and run(2000) == whole
    assert len(whole) < len(obs) and max(len(t) for t in whole) > 1  # associations that could go wrong


def test_pair_chunks_hold_the_budget_and_every_pair():
    """``TrackIndex.pair_chunks``: each chunk at most ``budget`` candidates (or one element alone), their
    union the pairs of one search, elements in order; with tracks moved since the snapshot."""
    from te_label.runs.aggregate.gating import TrackIndex, budget_chunks

    assert list(budget_chunks(np.array([3, 3, 3, 10, 1, 1]), 6)) == [(0, 2), (2, 3), (3, 4), (4, 6)]
    rng = np.random.default_rng(7)
    x = rng.uniform(0, 20, (400, 3))
    c = np.repeat(np.eye(3)[None] * 0.5, 400, 0)
    index = TrackIndex()
    for t in range(300):
        index.changed(t, c[t])
    x_b, c_b = rng.uniform(0, 20, (120, 3)), c[:120]
    index.pairs(x[:300], x_b, c_b, 0.04, 16.0)  # the snapshot: the first 300 tracks
    x[:40] += 3.0  # 40 of them move, 100 are new
    for t in list(range(40)) + list(range(300, 400)):
        index.changed(t, c[t])
    whole = set(zip(*(a.tolist() for a in index.pairs(x, x_b, c_b, 0.04, 16.0))))
    chunks = list(index.pair_chunks(x, x_b, c_b, 0.04, 16.0, budget=50))
    assert len(chunks) > 5
    got: list[tuple[int, int]] = []
    last = -1
    for i, j in chunks:
        assert len(i) <= 50 or len(set(j.tolist())) == 1
        if j.size:
            assert j.min() > last  # consecutive elements, each in one chunk
            last = int(j.max())
        got += list(zip(i.tolist(), j.tolist()))
    assert len(got) == len(set(got)) and set(got) == whole
    d = np.linalg.norm(x[:, None] - x_b[None], axis=2)
    assert {(int(a), int(b)) for a, b in zip(*np.nonzero(d < 4.0))} <= whole  # well inside the gate's reach
