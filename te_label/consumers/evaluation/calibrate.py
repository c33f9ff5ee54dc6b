"""Per-class score thresholds for a target precision, and recall by box size.

``class_thresholds``: for each class, the detections (over all images) are matched to the ground
truth of their class at IoU >= 0.5 by the COCO greedy rule (score order, each ground truth taken
once); at each distinct score ``t`` the precision is TP / detections with score >= t. The class's
threshold is the lowest ``t`` whose precision reaches the target (the most recall at that
precision), stored as ``t - 5e-6`` (boxes files round scores to 5 decimals). A class that never reaches it gets the score of its most precise operating point
(``target_met: false``); a class without detections on validation gets ``1.0`` (it stays silent
until calibrated on data that shows it), and one without ground truth keeps the floor ``min_score``
only if it has no detections either (else 1.0: every detection of it was false).

``recall_by_size``: the share of ground-truth boxes matched (IoU >= 0.5) by a detection of the
same class (class-aware) or of any class (class-agnostic), per bin of the box's geometric-mean
side ``sqrt(w * h)`` in pixels (< 16, 16-32, >= 32 by default).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from te_label.consumers.evaluation.detect import (
    Box,
    Image,
    _coco_match,
    _front_named,
    read_boxes_file,
    read_truth,
)
from te_label.foundation.geometry.boxes import iou_matrix
from te_label.foundation.records.classes import TE_CLASSES

SIZE_BINS_PX = (16.0, 32.0)
SCORE_RESOLUTION = 1e-5  # te-label detect writes scores rounded to 5 decimals


def _matched_at_50(truth: Sequence[Box], preds: Sequence[Box], images: set[Image], class_aware: bool = True):
    """Per prediction (score, matched) and per ground truth matched, grouped by class (or pooled); and the
    detection each matched ground truth took (``id(Box)`` -> Box)."""
    gt_by: dict = {}
    dt_by: dict = {}
    for b in truth:
        if b.image in images:
            gt_by.setdefault((b.class_id if class_aware else -1, b.image), []).append(b)
    for b in preds:
        if b.image in images:
            dt_by.setdefault((b.class_id if class_aware else -1, b.image), []).append(b)
    scores: dict[int, list[float]] = {}
    tps: dict[int, list[bool]] = {}
    gt_hit: dict[int, bool] = {}  # id(Box) -> matched
    match_of: dict[int, Box] = {}  # id(Box) of a matched ground truth -> its detection
    for key in set(gt_by) | set(dt_by):
        c = key[0]
        g = gt_by.get(key, [])
        d = sorted(dt_by.get(key, []), key=lambda b: -b.score)
        gxy = np.array([b.xyxy for b in g], dtype=float).reshape(-1, 4)
        dxy = np.array([b.xyxy for b in d], dtype=float).reshape(-1, 4)
        ious = iou_matrix(dxy, gxy)
        m = _coco_match(ious, np.array([0.5]))[0]
        scores.setdefault(c, []).extend(b.score for b in d)
        tps.setdefault(c, []).extend(bool(v) for v in m)
        # which ground truths were taken (replay the greedy rule)
        taken = np.zeros(len(g), dtype=bool)
        for di in range(len(d)):
            best, j = 0.5, -1
            for gi in range(len(g)):
                if not taken[gi] and ious[di, gi] >= best:
                    best, j = ious[di, gi], gi
            if j >= 0:
                taken[j] = True
                match_of[id(g[j])] = d[di]
        for gi, b in enumerate(g):
            gt_hit[id(b)] = bool(taken[gi])
    return scores, tps, gt_hit, match_of


def class_thresholds(
    truth: Sequence[Box], preds: Sequence[Box], images: Sequence[Image], target_precision: float = 0.95, min_score: float = 0.05
) -> dict:
    """``{"target_precision", "thresholds": {name: t}, "per_class": [...], "overall": {...}}``."""
    if not 0.0 < target_precision <= 1.0:
        raise ValueError(f"target precision must lie in (0, 1], got {target_precision}")
    ims = set(images)
    scores, tps, _, _ = _matched_at_50(truth, preds, ims)
    n_gt = {c.class_id: 0 for c in TE_CLASSES}
    for b in truth:
        if b.image in ims:
            n_gt[b.class_id] = n_gt.get(b.class_id, 0) + 1
    rows, out = [], {}
    kept_tp = kept_n = 0
    for c in TE_CLASSES:
        s = np.asarray(scores.get(c.class_id, []), dtype=float)
        t = np.asarray(tps.get(c.class_id, []), dtype=bool)
        row: dict = {"class_name": c.name, "gt": n_gt[c.class_id], "detections": int(len(s))}
        if len(s) == 0:
            thr, met, p, r, k_tp, k_n = (min_score if n_gt[c.class_id] == 0 else 1.0), False, None, 0.0, 0, 0
        else:
            order = np.argsort(-s, kind="mergesort")
            s, t = s[order], t[order]
            ctp = np.cumsum(t)
            n = np.arange(1, len(s) + 1)
            last = np.r_[s[1:] != s[:-1], True]  # operating points: distinct scores
            prec = ctp[last] / n[last]
            ok = np.nonzero(prec >= target_precision)[0]
            if len(ok):
                i, met = int(ok[-1]), True  # the lowest threshold reaching the target
            else:
                i, met = int(np.argmax(prec)), False
            if not ctp[last][i]:  # nothing right at any threshold: silence the class
                thr, p, k_tp, k_n = 1.0, None, 0, 0
            else:
                # just below the lowest kept score: boxes files round scores to 5 decimals
                thr, p, k_tp, k_n = float(s[last][i]) - SCORE_RESOLUTION / 2, float(prec[i]), int(ctp[last][i]), int(n[last][i])
            r = k_tp / n_gt[c.class_id] if n_gt[c.class_id] else None
        kept_tp += k_tp
        kept_n += k_n
        out[c.name] = round(float(thr), 6)
        rows.append({**row, "threshold": out[c.name], "target_met": met, "precision": p, "recall": r})
    total_gt = sum(n_gt.values())
    return {
        "target_precision": target_precision,
        "thresholds": out,
        "per_class": rows,
        "overall": {
            "precision": kept_tp / kept_n if kept_n else None,
            "recall": kept_tp / total_gt if total_gt else None,
            "kept": kept_n,
        },
    }


def precision_recall(truth: Sequence[Box], preds: Sequence[Box], images: Sequence[Image]) -> dict:
    """Precision and recall (IoU >= 0.5, class-aware) of every prediction given, per class and overall."""
    ims = set(images)
    _, tps, _, _ = _matched_at_50(truth, preds, ims)
    n_gt: dict[int, int] = {}
    for b in truth:
        if b.image in ims:
            n_gt[b.class_id] = n_gt.get(b.class_id, 0) + 1
    per_class, tp_all, n_all = {}, 0, 0
    for c in TE_CLASSES:
        t = tps.get(c.class_id, [])
        g = n_gt.get(c.class_id, 0)
        per_class[c.name] = {
            "gt": g,
            "kept": len(t),
            "precision": sum(t) / len(t) if t else None,
            "recall": sum(t) / g if g else None,
        }
        tp_all += sum(t)
        n_all += len(t)
    total = sum(n_gt.values())
    return {
        "precision": tp_all / n_all if n_all else None,
        "recall": tp_all / total if total else None,
        "per_class": per_class,
    }


def _size_bin(xyxy: tuple[float, float, float, float], edges: Sequence[float]) -> int:
    side = float(np.sqrt(max(xyxy[2] - xyxy[0], 0.0) * max(xyxy[3] - xyxy[1], 0.0)))
    return int(np.searchsorted(np.asarray(edges), side, side="right"))


def bin_names(edges: Sequence[float] = SIZE_BINS_PX) -> list[str]:
    e = [f"{v:g}" for v in edges]
    return [f"<{e[0]}"] + [f"{a}-{b}" for a, b in zip(e[:-1], e[1:])] + [f">={e[-1]}"]


def recall_by_size(
    truth: Sequence[Box], preds: Sequence[Box], images: Sequence[Image], conf: float = 0.0, edges: Sequence[float] = SIZE_BINS_PX
) -> dict:
    """Per size bin: ground truths, class-aware and class-agnostic recall of detections >= ``conf``."""
    ims = set(images)
    kept = [b for b in preds if b.score >= conf]
    _, _, aware, _ = _matched_at_50(truth, kept, ims, class_aware=True)
    _, _, agnostic, _ = _matched_at_50(truth, kept, ims, class_aware=False)
    names = bin_names(edges)
    n = np.zeros(len(names), dtype=int)
    hit_a = np.zeros(len(names), dtype=int)
    hit_g = np.zeros(len(names), dtype=int)
    for b in truth:
        if b.image not in ims:
            continue
        k = _size_bin(b.xyxy, edges)
        n[k] += 1
        hit_a[k] += aware.get(id(b), False)
        hit_g[k] += agnostic.get(id(b), False)
    return {
        name: {
            "gt": int(n[k]),
            "recall": float(hit_a[k] / n[k]) if n[k] else None,
            "recall_agnostic": float(hit_g[k] / n[k]) if n[k] else None,
        }
        for k, name in enumerate(names)
    }


# the 90% radius of a 2D isotropic Gaussian is sqrt(-2 ln 0.1) = 2.146 of its per-axis sigma
RADIUS90_PER_SIGMA = 2.146


def box_center_error(truth: Sequence[Box], preds: Sequence[Box], images: Sequence[Image], conf: float = 0.25) -> dict:
    """How far the centres of matched detections (score >= ``conf``, class-aware, IoU >= 0.5) lie from
    their ground truth's: in pixels, and as a share of the ground truth's long side (a detector's
    error grows with the box); ``sigma_rel`` is the per-axis 1-sigma share whose 2D 90% radius is the
    observed 90th percentile (``p90_rel / 2.146``): the lift's ``fusion.box_center_sigma_rel``."""
    ims = set(images)
    kept = [b for b in preds if b.score >= conf]
    _, _, _, match_of = _matched_at_50(truth, kept, ims, class_aware=True)
    px, rel = [], []
    for g in truth:
        d = match_of.get(id(g))
        if g.image not in ims or d is None:
            continue
        e = float(
            np.hypot(0.5 * (d.xyxy[0] + d.xyxy[2] - g.xyxy[0] - g.xyxy[2]), 0.5 * (d.xyxy[1] + d.xyxy[3] - g.xyxy[1] - g.xyxy[3]))
        )
        px.append(e)
        rel.append(e / max(g.xyxy[2] - g.xyxy[0], g.xyxy[3] - g.xyxy[1], 1e-9))
    if not px:
        return {"matched": 0}
    p90_rel = float(np.percentile(rel, 90))
    return {
        "matched": len(px),
        "conf": conf,
        "median_px": float(np.median(px)),
        "p90_px": float(np.percentile(px, 90)),
        "median_rel": float(np.median(rel)),
        "p90_rel": p90_rel,
        "sigma_rel": p90_rel / RADIUS90_PER_SIGMA,
    }


def center_report(
    pred_path: str | Path,
    truth_path: str | Path,
    dataroot: Optional[str | Path] = None,
    conf: float = 0.25,
    predicted_only: bool = False,
) -> dict:
    truth, preds, images = _load(pred_path, truth_path, dataroot, predicted_only)
    return box_center_error(truth.boxes, preds.boxes, images, conf)


def _load(pred_path: str | Path, truth_path: str | Path, dataroot: Optional[str | Path], predicted_only: bool = False):
    """Truth, predictions and the images evaluated (as ``eval-detect``: every annotated image, or
    with ``predicted_only`` those the predictions cover)."""
    preds = _front_named(read_boxes_file(pred_path))
    truth = _front_named(read_truth(truth_path, dataroot))
    seen = preds.images or set()
    images = truth.images if truth.images is not None else ({b.image for b in truth.boxes} | seen)
    return truth, preds, sorted(images & seen if predicted_only else images)


def calibrate(
    pred_path: str | Path,
    truth_path: str | Path,
    dataroot: Optional[str | Path] = None,
    target_precision: float = 0.95,
    card: Optional[str | Path] = None,
) -> dict:
    """``calibrate-detect``: thresholds for ``target_precision``; written into ``card`` when given."""
    truth, preds, images = _load(pred_path, truth_path, dataroot)
    report = class_thresholds(truth.boxes, preds.boxes, images, target_precision)
    report["validation"] = {"predictions": str(pred_path), "truth": str(truth_path), "images": len(images)}
    if card is not None:
        path = Path(card)
        d = json.loads(path.read_text()) if path.is_file() else {}
        d["class_thresholds"] = report["thresholds"]
        d["class_thresholds_calibration"] = {
            "target_precision": target_precision,
            "validation_images": len(images),
            "overall": report["overall"],
            "per_class": {r["class_name"]: {k: r[k] for k in ("precision", "recall", "target_met")} for r in report["per_class"]},
        }
        path.write_text(json.dumps(d, indent=2) + "\n")
    return report


def size_report(
    pred_path: str | Path,
    truth_path: str | Path,
    dataroot: Optional[str | Path] = None,
    conf: float = 0.0,
    predicted_only: bool = False,
) -> dict:
    truth, preds, images = _load(pred_path, truth_path, dataroot, predicted_only)
    return recall_by_size(truth.boxes, preds.boxes, images, conf)


def format_calibration(report: dict) -> str:
    lines = [f"per-class thresholds for precision >= {report['target_precision']:g} (IoU 0.5)"]
    lines.append(f"{'class':<15}{'gt':>5}{'det':>6}{'thr':>8}{'P':>7}{'R':>7}  met")

    def f(v):
        return "   -  " if v is None else f"{v:6.3f}"

    for r in report["per_class"]:
        lines.append(
            f"{r['class_name']:<15}{r['gt']:>5}{r['detections']:>6}{r['threshold']:>8.3f} {f(r['precision'])} {f(r['recall'])}  "
            f"{'yes' if r['target_met'] else 'no'}"
        )
    o = report["overall"]
    lines.append(f"{'all':<15}{'':>5}{o['kept']:>6}{'':>8} {f(o['precision'])} {f(o['recall'])}")
    return "\n".join(lines)
