"""Spatial gating for the association: only pairs that can pass the chi-square gate are ever formed.

The association tests r^T S^-1 r < chi2 for a residual r and a covariance S. Since
r^T S^-1 r >= |r|^2 / lambda_max(S) and lambda_max(S) <= trace(S) for a covariance, a pair can pass
only if |r| < sqrt(chi2 * trace(S)); with S = C_a + C_b (+ a floor), trace(S) <= max_a trace(C_a) +
trace(C_b) + trace(floor). A k-d tree (scipy's cKDTree) finds the pairs within that radius, so
the cost of a scene grows with its elements times their neighbours instead of elements squared,
and no pair the dense gate would accept is lost (the radius is an upper bound, the exact
Mahalanobis test runs on the candidates). The assignment then runs per connected component of
the gated pairs: a global assignment over a matrix padded with a prohibitive cost decomposes
exactly into those components (a pair across components costs the padding and is never matched).
"""

from __future__ import annotations

from typing import Iterator

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


def _trace(cov: np.ndarray) -> np.ndarray:
    return np.einsum("nii->n", cov)


def gated_pairs(
    x_a: np.ndarray, cov_a: np.ndarray, x_b: np.ndarray, cov_b: np.ndarray, floor_trace: float, chi2: float
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i into a, j into b) whose distance can pass the gate (a superset of those that do)."""
    if len(x_a) == 0 or len(x_b) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    radius = np.sqrt(chi2 * (float(_trace(cov_a).max()) + _trace(cov_b) + floor_trace))
    hits = cKDTree(x_a).query_ball_point(x_b, r=radius)
    j = np.repeat(np.arange(len(x_b)), [len(h) for h in hits])
    i = np.fromiter((k for h in hits for k in h), dtype=np.int64, count=len(j))
    return i, j.astype(np.int64)


def budget_chunks(counts: np.ndarray, budget: int) -> Iterator[tuple[int, int]]:
    """Consecutive ranges ``[lo, hi)`` of items whose ``counts`` sum to at most ``budget`` (an item over it alone).

    The candidate pairs of a dense scene are formed chunk by chunk, each chunk's counted in advance
    (``cKDTree.query_ball_point(..., return_length=True)``, which builds no lists), so their memory
    is bounded by the budget while a sparse scene still takes few, large chunks.
    """
    ends = np.cumsum(counts, dtype=np.int64)
    lo, n = 0, len(ends)
    while lo < n:
        base = int(ends[lo - 1]) if lo else 0
        hi = max(lo + 1, int(np.searchsorted(ends, base + budget, side="right")))
        yield lo, hi
        lo = hi


def _flatten(hits: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row per hit, hit) of ``query_ball_point``'s lists ``hits``, one list per row of ``rows``."""
    lens = [len(h) for h in hits]
    total = int(sum(lens))
    return np.repeat(rows, lens), np.fromiter((k for h in hits for k in h), dtype=np.int64, count=total)


class TrackIndex:
    """Radius search over the tracks of a scene, whose set grows and whose positions change step by step.

    A k-d tree over a snapshot of the positions serves the tracks that did not change since it was
    built; the tracks created or re-estimated since (``changed``) are searched apart, in a small tree
    over them. The snapshot is rebuilt when those exceed ``max(1024, 8 sqrt(n))``, so a step costs
    its elements times log n plus its changed tracks, not a new tree over every track (which made a
    long log quadratic in its tracks). The pairs are the same superset as ``gated_pairs`` gives (the
    radius uses the largest trace of the tracks' current covariances, kept beside them: one track
    whose covariance was wide once does not widen every later search), so the gate keeps exactly
    the same pairs.
    """

    def __init__(self) -> None:
        self._tree: cKDTree | None = None
        self._n_tree = 0
        self._changed: set[int] = set()
        self._trace = np.zeros(1024)  # each track's covariance trace now

    def _traces(self, first: int, traces: np.ndarray) -> None:
        end = first + len(traces)
        if end > len(self._trace):
            self._trace = np.concatenate([self._trace, np.zeros(max(end, 2 * len(self._trace)) - len(self._trace))])
        self._trace[first:end] = traces

    def changed(self, t: int, cov: np.ndarray) -> None:
        """Track ``t`` was created or moved; ``cov`` its covariance now."""
        self._traces(t, np.array([np.trace(cov)]))
        if t < self._n_tree:
            self._changed.add(t)

    def added(self, first: int, covs: np.ndarray) -> None:
        """Tracks ``first``, ``first + 1``, ... were created with covariances ``covs`` (n, 3, 3)."""
        if len(covs):
            self._traces(first, _trace(covs))
            self._changed.update(range(first, min(first + len(covs), self._n_tree)))

    def pairs(
        self, x: np.ndarray, x_b: np.ndarray, cov_b: np.ndarray, floor_trace: float, chi2: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (i into the tracks ``x``, j into the elements) that can pass the gate (see ``gated_pairs``)."""
        parts = list(self.pair_chunks(x, x_b, cov_b, floor_trace, chi2, budget=None))
        if not parts:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def pair_chunks(
        self, x: np.ndarray, x_b: np.ndarray, cov_b: np.ndarray, floor_trace: float, chi2: float, budget: int | None
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """``pairs`` in chunks of consecutive elements, each of at most ``budget`` candidates (None: one chunk)."""
        n = len(x)
        if n == 0 or len(x_b) == 0:
            return
        if self._tree is None or len(self._changed) + n - self._n_tree > max(1024, 8 * int(np.sqrt(n))):
            self._tree, self._n_tree = cKDTree(x, copy_data=True), n  # x is updated in place later
            self._changed.clear()
        radius = np.sqrt(chi2 * (float(self._trace[:n].max()) + _trace(cov_b) + floor_trace))
        stale = np.fromiter(self._changed, dtype=np.int64, count=len(self._changed))
        # their snapshot positions are old: their hits there are dropped, they are searched where they are now
        moved = np.concatenate([np.sort(stale), np.arange(self._n_tree, n, dtype=np.int64)])
        moved_tree = cKDTree(x[moved]) if moved.size else None
        if budget is None:
            ranges: Iterator[tuple[int, int]] = iter([(0, len(x_b))])
        else:
            counts = self._tree.query_ball_point(x_b, r=radius, return_length=True)
            if moved_tree is not None:
                counts = counts + moved_tree.query_ball_point(x_b, r=radius, return_length=True)
            ranges = budget_chunks(counts, budget)
        for lo, hi in ranges:
            rows = np.arange(lo, hi, dtype=np.int64)
            j, i = _flatten(self._tree.query_ball_point(x_b[lo:hi], r=radius[lo:hi]), rows)
            if stale.size:
                keep = ~np.isin(i, stale)
                i, j = i[keep], j[keep]
            if moved_tree is not None:
                mj, mk = _flatten(moved_tree.query_ball_point(x_b[lo:hi], r=radius[lo:hi]), rows)
                i, j = np.concatenate([i, moved[mk]]), np.concatenate([j, mj])
            yield i, j


def gated_self_pairs(x: np.ndarray, cov: np.ndarray, floor_trace: float, chi2: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (a < b) of one set whose distance can pass the gate for S = C_a + C_b + floor."""
    if len(x) < 2:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    radius = float(np.sqrt(chi2 * (2.0 * float(_trace(cov).max()) + floor_trace)))
    pairs = cKDTree(x).query_pairs(r=radius, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]  # (a, b) in row order, as numpy.triu_indices gives them
    return pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)


def _components(rows: np.ndarray, cols: np.ndarray, n_rows: int, n_cols: int) -> Iterator[np.ndarray]:
    """The pair indices of each connected component of the bipartite graph of the pairs."""
    graph = coo_matrix((np.ones(len(rows)), (rows, n_rows + cols)), shape=(n_rows + n_cols,) * 2)
    _, label = connected_components(graph, directed=False)
    pair_label = label[rows]
    order = np.argsort(pair_label, kind="stable")
    bounds = np.flatnonzero(np.diff(pair_label[order])) + 1
    yield from np.split(order, bounds)


def assign_sparse(rows: np.ndarray, cols: np.ndarray, cost: np.ndarray, n_rows: int, n_cols: int, big: float) -> dict[int, int]:
    """col -> row of the minimum-cost assignment over the given pairs (the others cost ``big``: never matched)."""
    matched: dict[int, int] = {}
    if len(rows) == 0:
        return matched
    for group in _components(rows, cols, n_rows, n_cols):
        comp_rows, r_at = np.unique(rows[group], return_inverse=True)
        comp_cols, c_at = np.unique(cols[group], return_inverse=True)
        dense = np.full((len(comp_rows), len(comp_cols)), big)
        dense[r_at, c_at] = cost[group]
        rr, cc = linear_sum_assignment(dense)
        for a, b in zip(rr, cc):
            if dense[a, b] < big:
                matched[int(comp_cols[b])] = int(comp_rows[a])
    return matched
