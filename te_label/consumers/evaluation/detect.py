"""``te-label eval-detect``: 2D TE detections against ground-truth boxes.

Metrics, per class and overall:

- COCO box AP (the pycocotools definition, re-implemented in numpy and tested against it):
  per image and class, detections sorted by score (stable) and cut at ``max_det``; each takes
  the unmatched ground truth of highest IoU at or above the threshold; AP is the mean of the
  interpolated precision at 101 recall points; ``mAP50`` at IoU 0.5, ``mAP50_95`` averaged over
  IoU 0.50:0.05:0.95; the overall value is the mean over the classes that have ground truth.
- precision and recall at the best-F1 operating point (IoU 0.5): per class, the score threshold
  that maximises F1 on that class's detections; overall, one threshold for all classes pooled.
- OpenLane-V2 DET_t, equal to the official devkit's number (``te_label.consumers.evaluation.det_t`` says how,
  with file names): per frame and attribute each prediction takes its nearest ground truth by IoU
  distance (1 - IoU, boxes as given, float32); in score order it is a TP when that distance is
  below 0.75 (IoU > 0.25) and that ground truth is free; frames pooled in frame order and sorted by
  score (equal scores in the order the devkit's pinned numpy sorts them); TP/FP, recall and
  precision in float32; 11-point interpolated AP; an attribute with neither ground truth nor
  predictions scores 1; DET_t is the mean over the 13 attributes.

Ground truth: an OpenLane-V2 folder (joined to the dataset's frames through ``--dataroot``;
boxes as given, info files without ``annotation`` not annotated), the sample's ``truth.parquet``,
or a boxes file. The images evaluated are those the ground truth annotates (see ``evaluate``
for those the predictions miss); an image the detector failed on (an error row) is evaluated
with no detections. ``ring_front_center`` and ``CAM_FRONT`` name the same front camera.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from te_label.foundation.errors import ConfigError, DatasetError, FrameError
from te_label.foundation.geometry.boxes import iou_matrix
from te_label.foundation.records import te_class, te_class_by_name
from te_label.foundation.records.classes import TE_CLASSES
from te_label.io.datasets import open_adapter
from te_label.stages.detect.boxes_file import BOX_FIELDS, is_missing, read_rows
from te_label.stages.detect.openlanev2 import OpenLaneV2Boxes

Image = tuple[str, str]  # (frame_token, camera)
IOU_THRESHOLDS = np.linspace(0.5, 0.95, 10)
RECALL_POINTS = np.linspace(0.0, 1.0, 101)
OLV2_DISTANCE_THRESHOLD = 0.75


@dataclass(frozen=True)
class Box:
    image: Image
    class_id: int
    xyxy: tuple[float, float, float, float]
    score: float = 1.0


@dataclass
class Boxes:
    boxes: list[Box]
    images: Optional[set[Image]]  # images annotated / seen (None: every image, absent ones have no box)
    errors: set[Image]


# --- reading ---------------------------------------------------------------------------------


def read_boxes_file(path: str | Path) -> Boxes:
    """A boxes file (``te-label detect`` output, or any in that format) as boxes and the images it covers."""

    path = Path(path).expanduser().resolve()
    if not path.is_file():
        raise DatasetError(f"boxes file does not exist: {path}")
    boxes, images, errors = [], set(), set()
    for i, row in enumerate(read_rows(path), 1):
        if not isinstance(row, dict) or "frame_token" not in row:
            raise DatasetError(f"boxes file {path} row {i}: needs a frame_token ({row!r})")
        image = (str(row["frame_token"]), str(row.get("camera") or "CAM_FRONT"))
        images.add(image)
        if not is_missing(row.get("error")) and str(row.get("error")).strip():
            errors.add(image)
            continue
        vals = [row.get(k) for k in BOX_FIELDS]
        if all(is_missing(v) for v in vals):
            continue
        try:
            xyxy = tuple(float(v) for v in vals)
            if not is_missing(row.get("class_id")):
                cid = te_class(int(row["class_id"])).class_id
            else:
                cid = te_class_by_name(str(row["class_name"])).class_id
        except Exception as exc:  # noqa: BLE001
            raise DatasetError(f"boxes file {path} row {i}: {exc}") from None
        score = row.get("score")
        boxes.append(Box(image, cid, xyxy, 1.0 if is_missing(score) else float(score)))
    return Boxes(boxes, images, errors)


def read_sample_truth(path: str | Path) -> Boxes:
    import pyarrow.parquet as pq

    path = Path(path)
    try:
        rows = pq.read_table(path).to_pylist()
    except Exception as exc:  # noqa: BLE001
        raise DatasetError(f"truth table {path} cannot be read: {exc}") from None
    out = []
    for r in rows:
        image = (str(r["frame_token"]), str(r.get("camera") or "CAM_FRONT"))
        out.append(
            Box(
                image,
                int(r["class_id"]),
                (float(r["x_min_px"]), float(r["y_min_px"]), float(r["x_max_px"]), float(r["y_max_px"])),
            )
        )
    return Boxes(out, None, set())


def read_openlanev2_truth(
    root: str | Path, dataroot: str | Path, dataset: str = "nuscenes", version: Optional[str] = None
) -> Boxes:

    olv2 = OpenLaneV2Boxes(root)
    adapter = open_adapter(dataset, str(dataroot), version=version, cameras=olv2.cameras)
    out, images = [], set()
    for key in adapter.frame_keys():
        try:
            elements = olv2.truth_for(adapter.load_frame(key))
        except FrameError as exc:
            raise DatasetError(f"ground truth: {exc}") from None
        if elements is None:  # no info file, or one without annotation (the test split): not annotated
            continue
        image = (key.frame_token, olv2.camera)
        images.add(image)
        out.extend(Box(image, class_id, xyxy) for class_id, xyxy, _ in elements)  # as given (the devkit's evaluation)
    return Boxes(out, images, set())


def read_truth(
    path: str | Path, dataroot: Optional[str | Path] = None, dataset: str = "nuscenes", version: Optional[str] = None
) -> Boxes:
    p = Path(path).expanduser()
    if p.is_dir():
        if dataroot is None:
            raise ConfigError(f"ground truth {p} is an OpenLane-V2 folder: give --dataroot so its files join the frames")
        return read_openlanev2_truth(p, dataroot, dataset, version)
    if not p.is_file():
        raise DatasetError(f"ground truth does not exist: {p}")
    if p.suffix.lower() == ".parquet":
        import pyarrow.parquet as pq

        names = set(pq.read_schema(p).names)
        if {"x_min_px", "class_id", "frame_token"} <= names:
            return read_sample_truth(p)
    return read_boxes_file(p)


# --- matching and AP -------------------------------------------------------------------------


def _coco_match(ious: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """(T, D) bool: detection d (score order) matched at threshold t (pycocotools' greedy rule)."""
    n_dt, n_gt = ious.shape
    matched = np.zeros((len(thresholds), n_dt), dtype=bool)
    for ti, t in enumerate(thresholds):
        taken = np.zeros(n_gt, dtype=bool)
        for d in range(n_dt):
            best, m = min(float(t), 1 - 1e-10), -1
            for g in range(n_gt):
                if taken[g] or ious[d, g] < best:
                    continue
                best, m = ious[d, g], g
            if m >= 0:
                taken[m] = True
                matched[ti, d] = True
    return matched


def _coco_ap(scores: np.ndarray, matched: np.ndarray, n_gt: int) -> np.ndarray:
    """AP per threshold from concatenated (image order) scores and (T, D) matches."""
    order = np.argsort(-scores, kind="mergesort")
    tps = matched[:, order]
    fps = ~tps
    tp_sum = np.cumsum(tps, axis=1).astype(float)
    fp_sum = np.cumsum(fps, axis=1).astype(float)
    ap = np.zeros(len(matched))
    for t in range(len(matched)):
        tp, fp = tp_sum[t], fp_sum[t]
        if len(tp) == 0:
            continue
        rc = tp / n_gt
        pr = (tp / (fp + tp + np.spacing(1))).tolist()
        for i in range(len(pr) - 1, 0, -1):
            if pr[i] > pr[i - 1]:
                pr[i - 1] = pr[i]
        inds = np.searchsorted(rc, RECALL_POINTS, side="left")
        q = [pr[i] if i < len(pr) else 0.0 for i in inds]
        ap[t] = float(np.mean(q))
    return ap


def _best_f1(scores: np.ndarray, tp: np.ndarray, n_gt: int) -> dict:
    if n_gt == 0:
        return {"precision": None, "recall": None, "f1": None, "conf": None}
    if len(scores) == 0:
        return {"precision": 0.0, "recall": 0.0, "f1": 0.0, "conf": None}
    order = np.argsort(-scores, kind="mergesort")
    s, t = scores[order], tp[order]
    ctp = np.cumsum(t)
    n = np.arange(1, len(t) + 1)
    # operating points are distinct score thresholds: the last detection of each run of equal scores
    last = np.r_[s[1:] != s[:-1], True]
    p, r = ctp[last] / n[last], ctp[last] / n_gt
    f1 = np.where(p + r > 0, 2 * p * r / np.where(p + r > 0, p + r, 1), 0.0)
    i = int(np.argmax(f1))
    return {"precision": float(p[i]), "recall": float(r[i]), "f1": float(f1[i]), "conf": float(s[last][i])}


def _olv2_ap(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> float:
    """OpenLane-V2 traffic-element AP of one attribute over frames of (gt xyxy, pred xyxy, scores), as the devkit computes it."""
    from te_label.consumers.evaluation.det_t import attribute_ap

    return float(attribute_ap(frames))


def evaluate_boxes(truth: Sequence[Box], preds: Sequence[Box], images: Sequence[Image], max_det: int = 100) -> dict:
    """The report for ``preds`` against ``truth`` over ``images`` (boxes on other images are ignored).

    Images are taken in sorted order (for OpenLane-V2 frame tokens ``<split>/<segment>/<timestamp>``:
    the order of the devkit's collections, its ``data_dict`` files list segments and timestamps
    sorted); within an image, boxes keep their order in ``truth`` and ``preds``.
    """
    from te_label.consumers.evaluation.det_t import det_t

    images = sorted(set(images))
    index = {im: i for i, im in enumerate(images)}
    gt_by = {}
    for b in truth:
        if b.image in index:
            gt_by.setdefault((b.class_id, b.image), []).append(b)
    dt_by = {}
    for b in preds:
        if b.image in index:
            dt_by.setdefault((b.class_id, b.image), []).append(b)

    per_class, coco_rows = [], []
    pooled_scores, pooled_tp, n_gt_all = [], [], 0
    for c in TE_CLASSES:
        scores, matches, n_gt, n_dt = [], [], 0, 0
        olv2_frames = []
        for im in images:
            g = gt_by.get((c.class_id, im), [])
            d = dt_by.get((c.class_id, im), [])
            n_gt += len(g)
            gxy = np.array([b.xyxy for b in g], dtype=float).reshape(-1, 4)
            d_all = np.array([b.xyxy for b in d], dtype=float).reshape(-1, 4)
            s_all = np.array([b.score for b in d], dtype=float)
            olv2_frames.append((gxy, d_all, s_all))
            if not g and not d:
                continue
            order = np.argsort(-s_all, kind="mergesort")[:max_det]
            n_dt += len(order)
            m = _coco_match(iou_matrix(d_all[order], gxy), IOU_THRESHOLDS)
            scores.append(s_all[order])
            matches.append(m)
        s = np.concatenate(scores) if scores else np.zeros(0)
        m = np.concatenate(matches, axis=1) if matches else np.zeros((len(IOU_THRESHOLDS), 0), dtype=bool)
        ap = _coco_ap(s, m, n_gt) if n_gt else None
        op = _best_f1(s, m[0] if len(m) else np.zeros(0, dtype=bool), n_gt)
        if n_gt:
            n_gt_all += n_gt
            pooled_scores.append(s)
            pooled_tp.append(m[0])
            coco_rows.append(ap)
        elif len(s):  # predictions of a class without ground truth: false positives for the pooled operating point
            pooled_scores.append(s)
            pooled_tp.append(np.zeros(len(s), dtype=bool))
        per_class.append(
            {
                "class_id": c.class_id,
                "class_name": c.name,
                "gt": n_gt,
                "predictions": n_dt,
                "mAP50": None if ap is None else float(ap[0]),
                "mAP50_95": None if ap is None else float(np.mean(ap)),
                **op,
                "olv2_ap": _olv2_ap(olv2_frames),
            }
        )
    op_all = _best_f1(
        np.concatenate(pooled_scores) if pooled_scores else np.zeros(0),
        np.concatenate(pooled_tp) if pooled_tp else np.zeros(0, dtype=bool),
        n_gt_all,
    )
    overall = {
        "gt": n_gt_all,
        "predictions": int(sum(r["predictions"] for r in per_class)),
        "classes_with_gt": len(coco_rows),
        "mAP50": float(np.mean([a[0] for a in coco_rows])) if coco_rows else None,
        "mAP50_95": float(np.mean([np.mean(a) for a in coco_rows])) if coco_rows else None,
        **op_all,
        "DET_t": det_t([r["olv2_ap"] for r in per_class]),
    }
    return {"images": len(images), "overall": overall, "per_class": per_class}


FRONT_ALIASES = {"ring_front_center": "CAM_FRONT"}  # subset_A's front camera is subset_B's CAM_FRONT (TEs live there only)


def _front_named(boxes: Boxes) -> Boxes:
    """The same boxes with the front camera under one name, so detections on either name meet the truth."""

    def im(i: Image) -> Image:
        return (i[0], FRONT_ALIASES.get(i[1], i[1]))

    return Boxes(
        [Box(im(b.image), b.class_id, b.xyxy, b.score) for b in boxes.boxes],
        None if boxes.images is None else {im(i) for i in boxes.images},
        {im(i) for i in boxes.errors},
    )


def evaluate(
    pred_path: str | Path,
    truth_path: str | Path,
    dataroot: Optional[str | Path] = None,
    dataset: str = "nuscenes",
    version: Optional[str] = None,
    max_det: int = 100,
    predicted_only: bool = False,
) -> dict:
    """The report of ``eval-detect``.

    Images evaluated: every image the ground truth annotates. One the predictions file does not
    cover (no row for it) counts as an image without detections, so that DET_t is the number the
    devkit gives for the whole annotated set (the devkit itself refuses predictions that miss a
    frame); ``predicted_only`` evaluates only the annotated images the predictions cover (e.g. a
    trial on part of a split; not comparable with published numbers). The report says how many
    there were either way. Predictions on images the truth does not annotate (e.g. info files
    without ``annotation``) are left out.
    """
    preds = _front_named(read_boxes_file(pred_path))
    truth = _front_named(read_truth(truth_path, dataroot, dataset, version))
    seen = preds.images or set()
    annotated = (seen | {b.image for b in truth.boxes}) if truth.images is None else truth.images
    if not seen & annotated:
        raise DatasetError(
            f"no image of the predictions {pred_path} is annotated in the ground truth {truth_path} "
            "(different frames or cameras?)"
        )
    not_seen = annotated - seen
    images = (annotated & seen) if predicted_only else annotated
    report = evaluate_boxes(truth.boxes, preds.boxes, sorted(images), max_det)
    report.update(
        {
            "predictions_file": str(pred_path),
            "truth": str(truth_path),
            "images_with_errors": len(preds.errors & images),
            "annotated_images_not_in_predictions": len(not_seen),
            "annotated_images_not_in_predictions_counted": bool(not_seen) and not predicted_only,
            "predicted_images_not_annotated": len(seen - annotated),
            "max_det": max_det,
        }
    )
    return report


def format_report(report: dict) -> str:
    def f(v: object) -> str:
        return "   -  " if v is None else f"{v:6.3f}"

    head = f"{'class':<14}{'gt':>6}{'pred':>7}  {'mAP50':>6} {'50:95':>6} {'P':>6} {'R':>6} {'F1':>6} {'conf':>6} {'DET_t':>6}"
    lines = [f"{report['images']} image(s); {report.get('images_with_errors', 0)} with a detection error", head, "-" * len(head)]
    missing = report.get("annotated_images_not_in_predictions", 0)
    if missing:
        how = (
            "counted with no detections"
            if report.get("annotated_images_not_in_predictions_counted")
            else "left out (--predicted-only)"
        )
        lines.insert(1, f"{missing} annotated image(s) have no row in the predictions: {how}")
    for r in report["per_class"]:
        lines.append(
            f"{r['class_name']:<14}{r['gt']:>6}{r['predictions']:>7}  {f(r['mAP50'])} {f(r['mAP50_95'])} {f(r['precision'])} "
            f"{f(r['recall'])} {f(r['f1'])} {f(r['conf'])} {f(r['olv2_ap'])}"
        )
    o = report["overall"]
    lines.append("-" * len(head))
    lines.append(
        f"{'all':<14}{o['gt']:>6}{o['predictions']:>7}  {f(o['mAP50'])} {f(o['mAP50_95'])} {f(o['precision'])} "
        f"{f(o['recall'])} {f(o['f1'])} {f(o['conf'])} {f(o['DET_t'])}"
    )
    lines.append(
        "mAP: COCO (101-point, mean over classes with ground truth); P/R at the best-F1 threshold (IoU 0.5; "
        "overall: one threshold, classes pooled); DET_t: OpenLane-V2 (IoU distance < 0.75, 11-point, mean of 13 attributes)"
    )
    return "\n".join(lines)


def write_report(report: dict, path: str | Path) -> None:
    Path(path).write_text(json.dumps(report, indent=2) + "\n")
