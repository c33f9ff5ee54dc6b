"""OpenLane-V2 DET_t, computed as the official devkit computes it.

The specification is the devkit (github.com/OpenDriveLab/OpenLane-V2):
``openlanev2/centerline/evaluation/evaluate.py`` (``_tpfp``, ``_AP``, ``_pr_curve``, ``evaluate``)
and ``openlanev2/centerline/evaluation/distance.py`` (``iou_distance``, ``pairwise``). Written here
from those definitions:

- boxes: ground truth ``points`` as the devkit's ``collect`` stores them (``np.float32``, as given:
  no clipping, no reordering of corners); predictions in ``np.float32`` as the devkit's baseline
  writes its submissions (``bbox[:-1].reshape(2, 2).astype(np.float32)``), scores in ``np.float32``.
- distance (``iou_distance``): ``1 - inter / union`` with ``inter = max(min(x2) - max(x1), 0) *
  max(min(y2) - max(y1), 0)`` and ``union = area_pred + area_gt - inter``, areas from the corners as
  given, in float32; a zero union gives NaN (0 / 0), which is never a match, and a NaN anywhere in a
  prediction's column makes its nearest distance NaN (``numpy.min`` propagates it).
- per frame and attribute (``_tpfp``): each prediction's nearest ground truth is the first row of
  least distance (``argmin(0)``); predictions visited in ``argsort(-confidence)`` order; a prediction
  is a TP when its nearest distance is ``< 0.75`` (IoU > 0.25) and that ground truth is still free,
  otherwise an FP; TP/FP flags are float32.
- per attribute (``_AP``): frames in the ground truth's order, each frame's predictions in their
  own order, concatenated and visited in ``argsort(-confidence)`` order; ``cumsum`` of the float32
  flags; ``recall = tp / max(n_gt, eps32)``, ``precision = tp / max(tp + fp, eps32)`` in float32;
  no predictions and no ground truth: AP 1.
- 11-point AP (``_pr_curve``): for ``thr`` in ``np.arange(0, 1 + 1e-3, 0.1)`` the largest precision
  at ``recall >= thr`` (0 when none), summed in float32 and divided by 11.
- DET_t: the float32 mean of the 13 attribute APs (attributes 0..12).

Two points depend on the numpy the devkit runs with. Its ``requirements.txt`` pins
``numpy >=1.22.0, <1.24.0``, so:

- ``recall >= thr`` compares a float32 array with a float64 scalar, which numpy < 2 evaluates in
  float32 (value-based casting): a recall of exactly k/10 always reaches the threshold k/10
  (numpy 2 would compare in float64, where float32 0.7 < 0.7000000000000001); here ``thr`` is cast
  to float32 explicitly.
- ``np.argsort`` with the default kind is numpy's introsort for those versions (median-of-three
  quicksort, insertion sort from 16 elements down, heapsort past the depth limit), which orders equal
  scores in its own, not stable, way. numpy >= 1.25 sorts with SIMD code on CPUs that have it, with
  another tie order. ``legacy_argsort`` reproduces the pinned version's order so that ties among
  scores give the official number whatever numpy and CPU run te-label; it is written in Python
  (numpy offers no kind with that tie order) and used only where two scores are equal.
"""

from __future__ import annotations

import math
import operator
from typing import Callable, Sequence

import numpy as np

DISTANCE_THRESHOLD = 0.75  # THRESHOLDS_IOU in evaluate.py: IoU distance < 0.75, i.e. IoU > 0.25
ATTRIBUTES = tuple(range(13))  # TRAFFIC_ELEMENT_ATTRIBUTE of openlanev2/utils.py: 0 unknown .. 12 slight_right
_EPS32 = np.finfo(np.float32).eps
_SMALL_QUICKSORT = 15  # numpy: SMALL_QUICKSORT, partitions of 17 or more elements are split
_THRESHOLDS32 = np.arange(0, 1 + 1e-3, 0.1).astype(np.float32)  # _pr_curve's thresholds as numpy < 2 compares them


def _less(a: float, b: float) -> bool:
    # numpy's float order for sorting: NaN after every number
    return a < b or (math.isnan(b) and not math.isnan(a))


def _heapsort(v: list, idx: list, lo: int, n: int, less: Callable[[float, float], bool]) -> None:
    """numpy's ``aheapsort`` on ``idx[lo:lo + n]`` (1-based heap indexing)."""

    def get(k: int) -> int:
        return idx[lo + k - 1]

    def put(k: int, val: int) -> None:
        idx[lo + k - 1] = val

    def sift_down(tmp: int, i: int, size: int) -> None:  # tmp enters the heap at position i
        j = i << 1
        while j <= size:
            if j < size and less(v[get(j)], v[get(j + 1)]):
                j += 1
            if less(v[tmp], v[get(j)]):
                put(i, get(j))
                i, j = j, j + j
            else:
                break
        put(i, tmp)

    for start in range(n >> 1, 0, -1):
        sift_down(get(start), start, n)
    while n > 1:
        tmp = get(n)
        put(n, get(1))
        n -= 1
        sift_down(tmp, 1, n)


def legacy_argsort(values: np.ndarray) -> np.ndarray:
    """``np.argsort(values)`` (default kind) as numpy 1.22/1.23 computes it, ties included."""
    values = np.asarray(values)
    n = len(values)
    if n < 2 or len(np.unique(values)) == n and not np.isnan(values).any():
        return np.argsort(values, kind="stable")  # no ties: every correct sort gives this permutation
    v = values.tolist()
    less = _less if np.isnan(values).any() else operator.lt  # the same order; the plain comparison is faster
    idx = list(range(n))
    stack: list[tuple[int, int, int]] = []
    pl, pr = 0, n - 1
    depth = 2 * (n.bit_length() - 1)  # npy_get_msb(n) * 2
    while True:
        if depth < 0:
            _heapsort(v, idx, pl, pr - pl + 1, less)
        else:
            while pr - pl > _SMALL_QUICKSORT:
                pm = pl + ((pr - pl) >> 1)
                if less(v[idx[pm]], v[idx[pl]]):
                    idx[pm], idx[pl] = idx[pl], idx[pm]
                if less(v[idx[pr]], v[idx[pm]]):
                    idx[pr], idx[pm] = idx[pm], idx[pr]
                if less(v[idx[pm]], v[idx[pl]]):
                    idx[pm], idx[pl] = idx[pl], idx[pm]
                vp = v[idx[pm]]
                pi, pj = pl, pr - 1
                idx[pm], idx[pj] = idx[pj], idx[pm]
                while True:
                    pi += 1
                    while less(v[idx[pi]], vp):
                        pi += 1
                    pj -= 1
                    while less(vp, v[idx[pj]]):
                        pj -= 1
                    if pi >= pj:
                        break
                    idx[pi], idx[pj] = idx[pj], idx[pi]
                pk = pr - 1
                idx[pi], idx[pk] = idx[pk], idx[pi]
                depth -= 1
                if pi - pl < pr - pi:  # the larger part waits on the stack
                    stack.append((pi + 1, pr, depth))
                    pr = pi - 1
                else:
                    stack.append((pl, pi - 1, depth))
                    pl = pi + 1
            for i in range(pl + 1, pr + 1):  # insertion sort
                vi = idx[i]
                vv = v[vi]
                j = i
                while j > pl and less(vv, v[idx[j - 1]]):
                    idx[j] = idx[j - 1]
                    j -= 1
                idx[j] = vi
        if not stack:
            break
        pl, pr, depth = stack.pop()
    return np.asarray(idx, dtype=np.intp)


def iou_distance(gt_xyxy: np.ndarray, pred_xyxy: np.ndarray) -> np.ndarray:
    """(G, P) float64 matrix of ``iou_distance(gt, pred)`` for float32 boxes ``x1, y1, x2, y2`` as given."""
    g = np.asarray(gt_xyxy, dtype=np.float32).reshape(-1, 4)
    p = np.asarray(pred_xyxy, dtype=np.float32).reshape(-1, 4)
    out = np.full((len(g), len(p)), 1024.0)  # pairwise's fill value (never left here: every pair is computed)
    if len(g) == 0 or len(p) == 0:
        return out
    gx1, gy1, gx2, gy2 = (g[:, k : k + 1] for k in range(4))
    px1, py1, px2, py2 = (p[None, :, k] for k in range(4))
    zero = np.float32(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        iw = np.maximum(np.minimum(px2, gx2) - np.maximum(px1, gx1), zero)
        ih = np.maximum(np.minimum(py2, gy2) - np.maximum(py1, gy1), zero)
        inter = iw * ih
        union = ((px2 - px1) * (py2 - py1) + (gx2 - gx1) * (gy2 - gy1)) - inter
        out[:] = np.float32(1) - inter / union
    return out


def tp_flags(distance: np.ndarray, scores32: np.ndarray) -> np.ndarray:
    """Float32 TP flags of one frame's predictions (their own order) against its ground truth."""
    n_gt, n_pred = distance.shape
    tp = np.zeros(n_pred, dtype=np.float32)
    if n_gt == 0 or n_pred == 0:
        return tp
    nearest = distance.argmin(0)
    dmin = distance.min(0)
    covered = np.zeros(n_gt, dtype=bool)
    for i in legacy_argsort(-scores32):
        if dmin[i] < DISTANCE_THRESHOLD and not covered[nearest[i]]:
            covered[nearest[i]] = True
            tp[i] = 1
    return tp


def eleven_point_ap(recall32: np.ndarray, precision32: np.ndarray) -> np.float32:
    ap = np.float32(0)
    for thr in _THRESHOLDS32:
        reached = precision32[recall32 >= thr]
        if reached.size:
            ap = np.float32(ap + reached.max())
    return np.float32(ap / np.float32(11))


def attribute_ap(frames: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.float32:
    """AP of one attribute over frames (in the ground truth's order) of (gt xyxy, pred xyxy, scores)."""
    flags, scores, n_gt = [], [], 0
    for gt, pred, score in frames:
        s32 = np.asarray(score, dtype=np.float32).reshape(-1)
        gt = np.asarray(gt).reshape(-1, 4)
        flags.append(tp_flags(iou_distance(gt, pred), s32))
        scores.append(s32)
        n_gt += len(gt)
    tp = np.concatenate(flags) if flags else np.zeros(0, dtype=np.float32)
    if len(tp) == 0 and n_gt == 0:
        return np.float32(1)
    order = legacy_argsort(-np.concatenate(scores)) if scores else np.zeros(0, dtype=np.intp)
    tp = tp[order]
    fp = (np.float32(1) - tp).astype(np.float32)
    tp_c = np.cumsum(tp, dtype=np.float32)
    fp_c = np.cumsum(fp, dtype=np.float32)
    recall = tp_c / np.float32(max(float(n_gt), float(_EPS32)))
    precision = tp_c / np.maximum(tp_c + fp_c, _EPS32)
    return eleven_point_ap(recall.astype(np.float32), precision.astype(np.float32))


def det_t(aps: Sequence[float]) -> float:
    """DET_t: the float32 mean of the 13 attribute APs."""
    return float(np.asarray(aps, dtype=np.float32).mean())
