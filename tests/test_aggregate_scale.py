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
