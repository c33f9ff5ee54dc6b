"""DET_t equal to the OpenLane-V2 devkit's: a transcription of its definitions, te-label, and the devkit's own numbers.

Three things are compared on 400 randomised cases (``olv2_det_cases.py``: equal scores, recalls of
exactly k/10, IoU of exactly 0.25, zero-area and corner-swapped ground truth, duplicates):

- the numbers the devkit's own functions gave on those cases under numpy 1.23.5, the numpy its
  ``requirements.txt`` pins (``data/olv2_det_t_official.json``, recorded once; its ``how`` says how),
- ``transcribe_det_t`` below, written here from the devkit's definitions with scalar float32
  arithmetic, one prediction at a time,
- te-label's ``evaluate_boxes`` and ``te-label eval-detect``.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import olv2_det_cases as C
import pytest
from conftest import run_cli

from te_label.consumers.evaluation.det_t import legacy_argsort
from te_label.consumers.evaluation.detect import Box, evaluate_boxes

DATA = Path(__file__).parent / "data"
OFFICIAL = json.loads((DATA / "olv2_det_t_official.json").read_text())["cases"]
CASES = C.cases()
F32 = np.float32


# --- the transcription ------------------------------------------------------------------------


def _iou_distance(g, p) -> float:
    """1 - IoU of two boxes [x1, y1, x2, y2] as given, float32 scalars, 0/0 -> NaN."""
    g = [F32(v) for v in g]
    p = [F32(v) for v in p]
    iw = max(min(p[2], g[2]) - max(p[0], g[0]), F32(0))
    ih = max(min(p[3], g[3]) - max(p[1], g[1]), F32(0))
    inter = iw * ih
    union = (p[2] - p[0]) * (p[3] - p[1]) + (g[2] - g[0]) * (g[3] - g[1]) - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return float(F32(1) - np.divide(inter, union, dtype=F32))


def _frame_tp(gts, preds, scores) -> list:
    tp = [F32(0)] * len(preds)
    if not gts or not preds:
        return tp
    nearest, dmin = [], []
    for p in preds:
        col = [_iou_distance(g, p) for g in gts]
        if any(math.isnan(d) for d in col):  # numpy's min propagates NaN; argmin points at the first NaN
            dmin.append(float("nan"))
            nearest.append(next(k for k, d in enumerate(col) if math.isnan(d)))
        else:
            m = min(col)
            dmin.append(m)
            nearest.append(col.index(m))
    free = [True] * len(gts)
    for i in legacy_argsort(-np.asarray(scores, dtype=F32)):
        if dmin[i] < 0.75 and free[nearest[i]]:
            free[nearest[i]] = False
            tp[i] = F32(1)
    return tp


def _attribute_ap(frames, a) -> F32:
    flags, scores, n_gt = [], [], 0
    for f in frames:
        gts = [g[:4] for g in f["gt"] if g[4] == a]
        preds = [p[:4] for p in f["pred"] if p[4] == a]
        s = [F32(p[5]) for p in f["pred"] if p[4] == a]
        flags += _frame_tp(gts, preds, s)
        scores += s
        n_gt += len(gts)
    if not flags and n_gt == 0:
        return F32(1)
    order = legacy_argsort(-np.asarray(scores, dtype=F32)) if scores else []
    tp_sum, fp_sum, recall, precision = F32(0), F32(0), [], []
    eps = np.finfo(F32).eps
    for i in order:
        tp_sum = F32(tp_sum + flags[i])
        fp_sum = F32(fp_sum + (F32(1) - flags[i]))
        recall.append(F32(tp_sum / F32(max(n_gt, eps))))
        precision.append(F32(tp_sum / max(F32(tp_sum + fp_sum), eps)))
    total = F32(0)
    for k in range(11):
        thr = F32(k * 0.1)  # np.arange(0, 1.001, 0.1)[k], compared in float32 as numpy < 2 does
        reached = [p for r, p in zip(recall, precision) if r >= thr]
        total = F32(total + (max(reached) if reached else F32(0)))
    return F32(total / F32(11))


def transcribe_det_t(frames) -> tuple[float, list[float]]:
    aps = [_attribute_ap(frames, a) for a in range(13)]
    return float(np.mean(np.asarray(aps, dtype=F32))), [float(x) for x in aps]


# --- te-label's side ------------------------------------------------------------------------


def _image(i: int) -> tuple[str, str]:
    return (f"val/00000/{i:03d}", "CAM_FRONT")


def _te_label(frames) -> dict:
    truth = [Box(_image(i), a, (x1, y1, x2, y2)) for i, f in enumerate(frames) for x1, y1, x2, y2, a in f["gt"]]
    preds = [Box(_image(i), a, (x1, y1, x2, y2), s) for i, f in enumerate(frames) for x1, y1, x2, y2, a, s in f["pred"]]
    return evaluate_boxes(truth, preds, [_image(i) for i in range(len(frames))])


# --- tests ----------------------------------------------------------------------------------


def test_legacy_argsort_orders_ties_as_the_pinned_numpy():
    recorded = json.loads((DATA / "numpy_1_23_argsort.json").read_text())["sha256"]
    arrays = C.argsort_cases()
    assert len(recorded) == len(arrays)
    for (dtype, values), want in zip(arrays, recorded):
        got = legacy_argsort(-np.asarray(values, dtype=dtype)).astype(np.int64)
        assert hashlib.sha256(got.tobytes()).hexdigest() == want, (dtype, len(values))
        assert np.all(np.diff(-np.asarray(values, dtype=dtype)[got]) >= 0)  # and it is a sort


def test_the_cases_exercise_what_matters():
    n_tied = sum(1 for c in CASES if any(len({p[5] for p in f["pred"]}) < len(f["pred"]) for f in c))
    n_exact = 0
    for c in CASES:
        for a in range(13):
            n = sum(1 for f in c for g in f["gt"] if g[4] == a)
            n_exact += n in (10, 20)
    assert len(CASES) == len(OFFICIAL) == 400
    assert n_tied > 150 and n_exact > 150
    partial = sum(1 for o in OFFICIAL if any(0 < a < 1 for a in o["ap"]))
    assert partial > 300  # most cases have an attribute strictly between 0 and 1


def test_transcription_equals_the_devkit_numbers():
    for k, (case, want) in enumerate(zip(CASES, OFFICIAL)):
        det, aps = transcribe_det_t(case)
        assert aps == pytest.approx(want["ap"], abs=1e-6), k
        assert det == pytest.approx(want["DET_t"], abs=1e-6), k


def test_te_label_equals_the_devkit_numbers():
    for k, (case, want) in enumerate(zip(CASES, OFFICIAL)):
        report = _te_label(case)
        aps = [r["olv2_ap"] for r in report["per_class"]]
        assert [r["class_id"] for r in report["per_class"]] == list(range(13))
        assert aps == pytest.approx(want["ap"], abs=1e-6), k
        assert report["overall"]["DET_t"] == pytest.approx(want["DET_t"], abs=1e-6), k


def test_float64_and_stable_order_would_not_be_equal():
    """The same definition in float64 with a stable sort (te-label before) misses the official number on many cases."""

    def naive_ap(frames, a):
        tps, confs, n_gt = [], [], 0
        for f in frames:
            g = np.array([x[:4] for x in f["gt"] if x[4] == a], dtype=float).reshape(-1, 4)
            p = np.array([x[:4] for x in f["pred"] if x[4] == a], dtype=float).reshape(-1, 4)
            s = np.array([x[5] for x in f["pred"] if x[4] == a], dtype=float)
            n_gt += len(g)
            tp = np.zeros(len(p))
            if len(g) and len(p):
                d = np.array([[_iou_distance(gg, pp) for pp in p] for gg in g])
                near, dmin, free = d.argmin(0), d.min(0), np.ones(len(g), bool)
                for i in np.argsort(-s, kind="stable"):
                    if dmin[i] < 0.75 and free[near[i]]:
                        free[near[i]] = False
                        tp[i] = 1
            tps.append(tp)
            confs.append(s)
        tp = np.concatenate(tps)
        if len(tp) == 0 and n_gt == 0:
            return 1.0
        o = np.argsort(-np.concatenate(confs), kind="stable")
        tc, fc = np.cumsum(tp[o]), np.cumsum(1 - tp[o])
        rc, pr = tc / max(n_gt, 1e-7), tc / np.maximum(tc + fc, 1e-7)
        return sum(float(pr[rc >= t].max()) if (rc >= t).any() else 0.0 for t in np.arange(0, 1.001, 0.1)) / 11

    off = sum(1 for c, o in zip(CASES[:200], OFFICIAL) if abs(np.mean([naive_ap(c, a) for a in range(13)]) - o["DET_t"]) > 1e-6)
    assert off >= 20, off


def test_eval_detect_cli_gives_the_devkit_number(tmp_path):
    """Boxes files through ``te-label eval-detect``: same DET_t (predictions and truth rows in case order)."""
    for k in (0, 1, 2, 3, 5, 8):
        frames = CASES[k]
        truth_rows, pred_rows = [], []
        for i, f in enumerate(frames):
            tok = _image(i)[0]
            truth_rows.append({"frame_token": tok, "x_min": None, "y_min": None, "x_max": None, "y_max": None})
            truth_rows += [
                {"frame_token": tok, "x_min": x1, "y_min": y1, "x_max": x2, "y_max": y2, "class_id": a}
                for x1, y1, x2, y2, a in f["gt"]
            ]
            pred_rows.append({"frame_token": tok, "x_min": None, "y_min": None, "x_max": None, "y_max": None})
            pred_rows += [
                {"frame_token": tok, "x_min": x1, "y_min": y1, "x_max": x2, "y_max": y2, "class_id": a, "score": s}
                for x1, y1, x2, y2, a, s in f["pred"]
            ]
        tp, pp, out = tmp_path / f"t{k}.jsonl", tmp_path / f"p{k}.jsonl", tmp_path / f"r{k}.json"
        tp.write_text("".join(json.dumps(r) + "\n" for r in truth_rows))
        pp.write_text("".join(json.dumps(r) + "\n" for r in pred_rows))
        run_cli("eval-detect", pp, "--truth", tp, "--json", out, check=True)
        report = json.loads(out.read_text())
        assert report["overall"]["DET_t"] == pytest.approx(OFFICIAL[k]["DET_t"], abs=1e-6), k


def test_eval_detect_on_the_sample_equals_the_transcription(sample20, tmp_path):
    """The sample's OpenLane-V2 folder as truth (joined to its nuScenes frames), jittered predictions with tied scores."""
    import random

    from te_label.io.datasets import open_adapter
    from te_label.stages.detect.openlanev2 import OpenLaneV2Boxes

    olv2 = OpenLaneV2Boxes(sample20 / "openlanev2")
    adapter = open_adapter("nuscenes", str(sample20 / "nuscenes"), cameras=("CAM_FRONT",))
    rng = random.Random(5)
    frames, rows = [], []
    for key in sorted(adapter.frame_keys(), key=lambda k: k.frame_token):  # eval-detect pools images in sorted order
        truth = olv2.truth_for(adapter.load_frame(key))
        if truth is None:
            continue
        f = {"gt": [(*xyxy, a) for a, xyxy, _ in truth], "pred": []}
        for a, (x1, y1, x2, y2), _ in truth:
            if rng.random() < 0.8:
                d = rng.choice([0.0, 1.0, 3.0, 0.5 * (x2 - x1)])
                f["pred"].append((x1 + d, y1, x2 + d, y2, a if rng.random() < 0.9 else (a + 1) % 13, rng.choice(C.SCORES_TIED)))
        for _ in range(rng.randint(0, 2)):
            x, y = rng.uniform(0, 1500), rng.uniform(0, 800)
            f["pred"].append((x, y, x + 20, y + 40, rng.randrange(13), rng.choice(C.SCORES_TIED)))
        frames.append(f)
        rows.append(
            {"frame_token": key.frame_token, "camera": "CAM_FRONT", "x_min": None, "y_min": None, "x_max": None, "y_max": None}
        )
        rows += [
            {
                "frame_token": key.frame_token,
                "camera": "CAM_FRONT",
                "x_min": x1,
                "y_min": y1,
                "x_max": x2,
                "y_max": y2,
                "class_id": a,
                "score": s,
            }
            for x1, y1, x2, y2, a, s in f["pred"]
        ]
    assert len(frames) >= 15 and sum(len(f["gt"]) for f in frames) > 20
    preds, out = tmp_path / "p.jsonl", tmp_path / "r.json"
    preds.write_text("".join(json.dumps(r) + "\n" for r in rows))
    run_cli(
        "eval-detect", preds, "--truth", sample20 / "openlanev2", "--dataroot", sample20 / "nuscenes", "--json", out, check=True
    )
    report = json.loads(out.read_text())
    det, aps = transcribe_det_t(frames)
    assert 0.2 < det < 1.0
    assert [r["olv2_ap"] for r in report["per_class"]] == pytest.approx(aps, abs=1e-6)
    assert report["overall"]["DET_t"] == pytest.approx(det, abs=1e-6) and report["images"] == len(frames)
