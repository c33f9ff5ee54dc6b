#!/usr/bin/env python3
"""Fit the calibration factors of the 90% bounds on a labelled run whose truth is known.

    python scripts/fit_bound_calibration.py RUN TRUTH [--json factors.json]

RUN is a run folder labelled with the ``robust`` fusion rule (``te-label run``), TRUTH its truth table
(e.g. the built-in sample's ``truth.parquet``). Fit on one sample and check on others
(``te-label eval-3d`` and ``te-label aggregate --truth`` print the share of errors within the bound).

- single-frame (``CALIBRATION`` in ``te_label/stages/lift/uncertainty.py``): per depth source and range
  bin of the element's depth (``uncertainty.range_bin``), the factor that puts 90% of the errors at or
  under the bound: the 90th percentile of ``error / (bound / factor in use)``;
- aggregated (``BOUND_CALIBRATION`` in ``te_label/runs/aggregate/estimate.py``): the run is aggregated
  again into a temporary copy, recording each track's uncalibrated bound (``Estimate.bound_raw_m``) and
  floor (``bound_floor_m``); per track method and range bin of the mean observation range, the smallest
  factor ``f`` with 90% of the observations' errors at or under ``max(f * raw, floor)`` (1.0 where the
  floors alone already hold 90%, or where a group has fewer than ``MIN_GROUP`` observations).

It prints the factors and the coverage they give; it changes no code (copy the factors by hand). The
aggregation is recorded by wrapping ``te_label.runs.aggregate.scene._element`` in this process only.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from te_label.consumers.evaluation.lift3d import assign_truth, read_truth  # noqa: E402
from te_label.io.shards.reader import run_folder_shards  # noqa: E402
from te_label.runs.aggregate import estimate as est  # noqa: E402
from te_label.runs.aggregate import run as run_mod  # noqa: E402
from te_label.runs.aggregate import scene as scene_mod  # noqa: E402
from te_label.stages.lift import uncertainty  # noqa: E402

QUANTILE = 0.9
MIN_GROUP = 20
PLATEAU = 0.0


def _truth(run: Path, truth_path: Path) -> dict:
    rows = read_truth(truth_path, ("frame_token", "te_id", "center_ego_m", "depth_m"))
    return assign_truth(run_folder_shards(run)[1], rows)[0]


def single_frame(run: Path, truth_path: Path) -> dict:
    truth = _truth(run, truth_path)
    ratios: dict[tuple[str, int], list[float]] = defaultdict(list)
    for f in run_folder_shards(run)[1]:
        for row in pq.read_table(f, columns=["frame_token", "status", "tes"]).to_pylist():
            for te in row["tes"] or ():
                t = truth.get((row["frame_token"], te["te_id"]))
                if t is None or te.get("error_bound_90_m") is None:
                    continue
                key = (te["depth_source"], uncertainty.range_bin(te["depth_m"]))
                raw = te["error_bound_90_m"] / uncertainty.CALIBRATION[key]
                err = float(np.linalg.norm(np.asarray(te["center_ego_m"]) - np.asarray(t["center_ego_m"])))
                ratios[key].append(err / raw)
    out = {}
    for key in sorted(uncertainty.CALIBRATION):
        r = np.asarray(ratios.get(key, []))
        if r.size >= MIN_GROUP:
            f = float(np.quantile(r, QUANTILE))
            out[f"{key[0]}/{key[1]}"] = {"n": int(r.size), "factor_now": uncertainty.CALIBRATION[key], "fitted": round(f, 3)}
        else:
            out[f"{key[0]}/{key[1]}"] = {"n": int(r.size), "factor_now": uncertainty.CALIBRATION[key], "fitted": None}
    for source in sorted({k[0] for k in uncertainty.CALIBRATION}):
        r = np.concatenate([np.asarray(v) for k, v in ratios.items() if k[0] == source] or [np.zeros(0)])
        if r.size >= MIN_GROUP:
            f = float(np.quantile(r, QUANTILE))
            out[f"{source}/all"] = {"n": int(r.size), "factor_now": float("nan"), "fitted": round(f, 3)}
    return out


def aggregated(run: Path, truth_path: Path) -> dict:
    truth = _truth(run, truth_path)
    recorded: dict[tuple[str, str], est.Estimate] = {}
    scene_rows: list = []
    element, aggregate_scene = scene_mod._element, run_mod.aggregate_scene

    def record_scene(rows, *args, **kwargs):
        scene_rows[:] = [rows]
        return aggregate_scene(rows, *args, **kwargs)

    def record_element(te, o, track_id, track, *args, **kwargs):
        recorded[(scene_rows[0][o.frame_index]["frame_token"], str(te["te_id"]))] = track.estimate
        return element(te, o, track_id, track, *args, **kwargs)

    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / run.name
        copy.mkdir()
        for name in ("shards", "config.json", "run.json"):
            src = run / name
            if src.is_dir():
                shutil.copytree(src, copy / name)
            elif src.is_file():
                shutil.copy2(src, copy / name)
        scene_mod._element, run_mod.aggregate_scene = record_element, record_scene
        try:
            run_mod.aggregate_run(copy, force=True, log=lambda _: None)
        finally:
            scene_mod._element, run_mod.aggregate_scene = element, aggregate_scene
        groups: dict[tuple[str, int], list[tuple[float, float, float]]] = defaultdict(list)
        for f in sorted((copy / "aggregate").glob("*.parquet")):
            for row in pq.read_table(f, columns=["frame_token", "tes"]).to_pylist():
                for te in row["tes"]:
                    t = truth.get((row["frame_token"], str(te["te_id"])))
                    e = recorded.get((row["frame_token"], str(te["te_id"])))
                    if t is None or e is None or e.method == est.METHOD_SINGLE:
                        continue  # a track seen once keeps its single-frame bound
                    err = float(np.linalg.norm(np.asarray(te["agg_center_ego_m"]) - np.asarray(t["center_ego_m"])))
                    key = (e.method, est._range_bin(e.mean_range_m))
                    groups[key].append((err, e.bound_raw_m, e.bound_floor_m))
    out = {}
    for key in sorted(groups):
        g = np.asarray(groups[key])
        err, raw, floor = g.T
        if len(g) < MIN_GROUP:
            f = None
        else:
            f = _smallest_factor(err, raw, floor)
        now = est.BOUND_CALIBRATION[key]
        out[f"{key[0]}/{key[1]}"] = {
            "n": len(g),
            "factor_now": now,
            "coverage_now": float(np.mean(err <= np.maximum(now * raw, floor))),
            "fitted": None if f is None else round(f, 3),
            "coverage_fitted": None if f is None else float(np.mean(err <= np.maximum(f * raw, floor))),
        }
    for method in sorted({k[0] for k in groups}):
        g = np.concatenate([np.asarray(v) for k, v in groups.items() if k[0] == method])
        if len(g) >= MIN_GROUP:
            err, raw, floor = g.T
            f = _smallest_factor(err, raw, floor)
            out[f"{method}/all"] = {
                "n": len(g),
                "factor_now": float("nan"),
                "fitted": round(f, 3),
                "coverage_fitted": float(np.mean(err <= np.maximum(f * raw, floor))),
            }
    return out


def _smallest_factor(err: np.ndarray, raw: np.ndarray, floor: np.ndarray) -> float:
    """The factor at the 90th percentile of ``error / raw``, moved down to the start of its coverage plateau.

    The observations of one track share one error and one bound, so coverage rises in steps: where it is
    flat around the quantile (within ``PLATEAU`` of its value there), the smallest factor of the flat part.
    1.0 when the floors alone hold 90%.
    """
    if np.mean(err <= floor) >= QUANTILE:
        return 1.0
    need = np.where(err <= floor, 0.0, err / np.maximum(raw, 1e-12))
    f = float(np.quantile(need, QUANTILE))
    target = float(np.mean(need <= f)) - PLATEAU
    candidates = np.unique(need[(need <= f) & (need > 0)])
    ok = [c for c in candidates if np.mean(need <= c) >= target]
    return float(ok[0]) if ok else f


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("truth", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    result = {"single_frame": single_frame(args.run, args.truth), "aggregated": aggregated(args.run, args.truth)}
    for part, groups in result.items():
        print(part)
        for key, g in groups.items():
            extra = f"  coverage now {100 * g['coverage_now']:.1f}%" if "coverage_now" in g else ""
            if g.get("coverage_fitted") is not None:
                extra += f", at fitted {100 * g['coverage_fitted']:.1f}%"
            print(f"  {key:<18} n {g['n']:>5}  factor now {g['factor_now']:.3f}  fitted {g['fitted']}{extra}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
