#!/usr/bin/env python3
"""Fit the calibration factors of the 90% bounds on labelled runs whose truth is known.

    python scripts/fit_bound_calibration.py RUN TRUTH [RUN TRUTH ...] [--json factors.json]

Each RUN is a run folder labelled with the ``robust`` fusion rule (``te-label run``), TRUTH its truth
table (e.g. the built-in sample's ``truth.parquet``); several pairs are pooled. Fit on samples disjoint
from those you report on (``te-label eval-3d`` and ``te-label aggregate --truth`` print the share of
errors within the bound).

- single-frame (``CALIBRATION`` in ``te_label/stages/lift/uncertainty.py``): per depth source and range
  bin of the element's depth (``uncertainty.range_bin``), the factor that puts 90% of the errors at or
  under the bound: the 90th percentile of ``error / (bound / factor in use)``;
- aggregated (``BOUND_CALIBRATION`` in ``te_label/runs/aggregate/estimate.py``): each run is aggregated
  again into a temporary copy, recording each track's uncalibrated bound (``Estimate.bound_raw_m``) and
  floor (``bound_floor_m``); per track method and range bin of the mean observation range, the smallest
  factor ``f`` with 90% of the observations' errors at or under ``max(f * raw, floor)`` (1.0 where the
  floors alone already hold 90%).

Observations of one element are not independent (a monocular element's frames share its size against
the prior; a LiDAR element's its surface and what stands behind it), so a group is sized by its
**independent elements**: distinct truth elements (``element_id`` of the truth table, per TRUTH; the
frame's ``te_id`` is not stable over a scene). The rule, the same for every family (a depth source, or
a track method):

- the family's **pooled** factor (all its range bins), when it has at least ``MIN_ELEMENTS`` elements;
  else 1.0 (too few to calibrate);
- a range bin gets **its own** factor only where it has at least ``MIN_ELEMENTS`` elements and the
  pooled factor lies outside the bin's 95% interval (a bootstrap over its elements, ``BOOTSTRAP``
  resamples): a clear range trend; else the pooled factor.

The printout gives per group the observations (n), elements (el), the factor in use, the fitted one
with its interval, and the factor the rule chooses. It changes no code (copy the chosen factors by
hand). The tracks' estimates are recorded with ``aggregate_run(..., on_element=...)`` while each run is
aggregated again into a temporary copy (the aggregate table keeps only the calibrated bound).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from te_label.consumers.evaluation.lift3d import assign_truth, read_truth  # noqa: E402
from te_label.io.shards.reader import run_folder_shards  # noqa: E402
from te_label.runs.aggregate import estimate as est  # noqa: E402
from te_label.runs.aggregate.records import METHOD_SINGLE  # noqa: E402
from te_label.runs.aggregate.run import aggregate_run  # noqa: E402
from te_label.stages.lift import uncertainty  # noqa: E402

QUANTILE = 0.9
MIN_ELEMENTS = 30  # independent elements a group needs for a factor of its own (chosen before any fit)
BOOTSTRAP = 1000
INTERVAL = (0.025, 0.975)
PLATEAU = 0.0
SEED = 0

# one group's samples: (error, raw bound, floor) per observation and its element's key
Group = list[tuple[float, float, float, tuple[int, int]]]


def _truth(run: Path, truth_path: Path) -> dict[tuple[str, str], dict[str, Any]]:
    rows = read_truth(truth_path, ("frame_token", "te_id", "element_id", "center_ego_m", "depth_m"))
    return assign_truth(run_folder_shards(run)[1], rows)[0]


def single_frame_groups(pairs: list[tuple[Path, Path]]) -> dict[tuple[str, int], Group]:
    """(source, range bin) -> (error, bound / factor in use, 0, element) of every matched element."""
    groups: dict[tuple[str, int], Group] = defaultdict(list)
    for k, (run, truth_path) in enumerate(pairs):
        truth = _truth(run, truth_path)
        for f in run_folder_shards(run)[1]:
            for row in pq.read_table(f, columns=["frame_token", "status", "tes"]).to_pylist():
                for te in row["tes"] or ():
                    t = truth.get((row["frame_token"], te["te_id"]))
                    if t is None or te.get("error_bound_90_m") is None:
                        continue
                    key = (te["depth_source"], uncertainty.range_bin(te["depth_m"]))
                    raw = te["error_bound_90_m"] / uncertainty.CALIBRATION[key]
                    err = float(np.linalg.norm(np.asarray(te["center_ego_m"]) - np.asarray(t["center_ego_m"])))
                    groups[key].append((err, raw, 0.0, (k, int(t["element_id"]))))
    return groups


def aggregated_groups(pairs: list[tuple[Path, Path]]) -> dict[tuple[str, int], Group]:
    """(track method, range bin) -> (error, raw bound, floor, element) of every observation of a track."""
    groups: dict[tuple[str, int], Group] = defaultdict(list)
    for k, (run, truth_path) in enumerate(pairs):
        truth = _truth(run, truth_path)
        for key, rows in _aggregate_once(run, truth).items():
            groups[key].extend((err, raw, floor, (k, el)) for err, raw, floor, el in rows)
    return groups


def _aggregate_once(
    run: Path, truth: dict[tuple[str, str], dict[str, Any]]
) -> dict[tuple[str, int], list[tuple[float, float, float, int]]]:
    recorded: dict[tuple[str, str], est.Estimate] = {}

    def record(frame_token: str, te_id: str, estimate: est.Estimate) -> None:
        recorded[(frame_token, te_id)] = estimate

    groups: dict[tuple[str, int], list[tuple[float, float, float, int]]] = defaultdict(list)
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / run.name
        copy.mkdir()
        for name in ("shards", "config.json", "run.json"):
            src = run / name
            if src.is_dir():
                shutil.copytree(src, copy / name)
            elif src.is_file():
                shutil.copy2(src, copy / name)
        aggregate_run(copy, force=True, log=lambda _: None, on_element=record)
        for f in sorted((copy / "aggregate").glob("*.parquet")):
            for row in pq.read_table(f, columns=["frame_token", "tes"]).to_pylist():
                for te in row["tes"]:
                    t = truth.get((row["frame_token"], str(te["te_id"])))
                    e = recorded.get((row["frame_token"], str(te["te_id"])))
                    if t is None or e is None or e.method == METHOD_SINGLE:
                        continue  # a track seen once keeps its single-frame bound
                    err = float(np.linalg.norm(np.asarray(te["agg_center_ego_m"]) - np.asarray(t["center_ego_m"])))
                    key = (e.method, est.range_bin(e.mean_range_m))
                    groups[key].append((err, e.bound_raw_m, e.bound_floor_m, int(t["element_id"])))
    return groups


def _quantile_factor(err: np.ndarray, raw: np.ndarray, floor: np.ndarray) -> float:
    """The single-frame factor: the 90th percentile of error over the uncalibrated bound (no floors)."""
    return float(np.quantile(err / np.maximum(raw, 1e-12), QUANTILE))


def _bootstrap(
    g: Group, fit: Callable[[np.ndarray, np.ndarray, np.ndarray], float], rng: np.random.Generator
) -> tuple[float, float]:
    """The 95% interval of ``fit`` over resamples of the group's elements (each with all its observations)."""
    arr = np.asarray([x[:3] for x in g])
    keys = [x[3] for x in g]
    index: dict[tuple[int, int], list[int]] = defaultdict(list)
    for i, key in enumerate(keys):
        index[key].append(i)
    members = [np.asarray(v) for v in index.values()]
    values = []
    for _ in range(BOOTSTRAP):
        pick = rng.integers(0, len(members), len(members))
        rows = arr[np.concatenate([members[j] for j in pick])]
        values.append(fit(*rows.T))
    lo, hi = np.quantile(values, INTERVAL)
    return float(lo), float(hi)


def fit_family(
    groups: dict[tuple[str, int], Group],
    now: dict[tuple[str, int], float],
    fit: Callable[[np.ndarray, np.ndarray, np.ndarray], float],
    coverage: Callable[[np.ndarray, np.ndarray, np.ndarray, float], float],
) -> dict[str, dict[str, Any]]:
    """Per group and per family (``name/all``): counts, the factors in use, fitted and chosen (see the module text).

    Of the bins whose interval excludes the pooled factor, the one farthest from it (in ratio) leaves the pool,
    which is fitted again on the bins that remain, until no further bin leaves (a bin that left stays out). Where the remaining bins hold fewer than
    ``MIN_ELEMENTS`` elements they take the factor of the whole family, and 1.0 where that has too few too.
    """
    rng = np.random.default_rng(SEED)
    out: dict[str, dict[str, Any]] = {}
    keys = sorted(set(groups) | set(now))

    def pooled_factor(members: list[tuple[str, int]]) -> tuple[Optional[float], int, int]:
        g = [x for k in members for x in groups.get(k, [])]
        n_el = len({x[3] for x in g})
        return (round(fit(*np.asarray([x[:3] for x in g]).T), 3) if n_el >= MIN_ELEMENTS else None), len(g), n_el

    for family in sorted({k[0] for k in keys}):
        members = [k for k in keys if k[0] == family]
        own: dict[tuple[str, int], float] = {}
        interval: dict[tuple[str, int], tuple[float, float]] = {}
        for key in members:
            g = groups.get(key, [])
            if len({x[3] for x in g}) >= MIN_ELEMENTS:
                own[key] = round(fit(*np.asarray([x[:3] for x in g]).T), 3)
                interval[key] = _bootstrap(g, fit, rng)
        whole, n_all, el_all = pooled_factor(members)
        split: set[tuple[str, int]] = set()
        while True:
            rest, n_rest, el_rest = pooled_factor([k for k in members if k not in split])
            ref = rest if rest is not None else whole if whole is not None else 1.0
            leave = [k for k in own if k not in split and not interval[k][0] <= ref <= interval[k][1]]
            if not leave:
                break
            split.add(max(leave, key=lambda k: abs(np.log(own[k] / ref))))  # the farthest first, then refit
        why_pool = "pooled" if rest is not None else "pooled over all bins" if whole is not None else "too few: 1.0"
        for key in members:
            g = groups.get(key, [])
            row: dict[str, Any] = {"n": len(g), "elements": len({x[3] for x in g}), "factor_now": now.get(key, float("nan"))}
            chosen = own[key] if key in split else ref
            row.update(
                fitted=own.get(key),
                interval=[round(v, 3) for v in interval[key]] if key in interval else None,
                chosen=chosen,
                why="own: the pool lies outside its interval" if key in split else why_pool,
            )
            if g:
                err, raw, floor = np.asarray([x[:3] for x in g]).T
                row["coverage_now"] = coverage(err, raw, floor, row["factor_now"])
                row["coverage_chosen"] = coverage(err, raw, floor, chosen)
            out[f"{family}/{key[1]}"] = row
        out[f"{family}/all"] = {"n": n_all, "elements": el_all, "factor_now": float("nan"), "fitted": whole}
        if split:
            out[f"{family}/pool"] = {"n": n_rest, "elements": el_rest, "factor_now": float("nan"), "fitted": rest}
    return out


def single_frame(pairs: list[tuple[Path, Path]]) -> dict[str, dict[str, Any]]:
    return fit_family(
        single_frame_groups(pairs),
        uncertainty.CALIBRATION,
        _quantile_factor,
        lambda err, raw, floor, f: float(np.mean(err <= f * raw)),
    )


def aggregated(pairs: list[tuple[Path, Path]]) -> dict[str, dict[str, Any]]:
    groups = {k: v for k, v in aggregated_groups(pairs).items()}
    now = {k: v for k, v in est.BOUND_CALIBRATION.items() if k[0] != METHOD_SINGLE}
    return fit_family(groups, now, _smallest_factor, lambda err, raw, floor, f: float(np.mean(err <= np.maximum(f * raw, floor))))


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
    ordered = np.sort(need)
    target = float(np.searchsorted(ordered, f, side="right")) / need.size - PLATEAU
    candidates = np.unique(need[(need <= f) & (need > 0)])
    ok = candidates[np.searchsorted(ordered, candidates, side="right") / need.size >= target]
    return float(ok[0]) if ok.size else f


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("pairs", type=Path, nargs="+", metavar="RUN TRUTH", help="run folders, each followed by its truth table")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if len(args.pairs) % 2:
        ap.error("give RUN TRUTH pairs: an odd number of paths was given")
    pairs = list(zip(args.pairs[::2], args.pairs[1::2]))
    for run, truth in pairs:
        if not (run / "shards").is_dir():
            ap.error(f"{run} is not a run folder (no shards/)")
        if not truth.is_file():
            ap.error(f"{truth} is not a truth table")
    result: dict[str, Any] = {
        "pairs": [[str(r), str(t)] for r, t in pairs],
        "single_frame": single_frame(pairs),
        "aggregated": aggregated(pairs),
    }
    for part in ("single_frame", "aggregated"):
        print(part)
        for key, g in result[part].items():
            fitted = "None" if g["fitted"] is None else f"{g['fitted']:.3f}"
            line = f"  {key:<18} n {g['n']:>5}  el {g['elements']:>4}  factor now {g['factor_now']:.3f}  fitted {fitted}"
            if g.get("interval"):
                line += f" [{g['interval'][0]:.3f}, {g['interval'][1]:.3f}]"
            if "chosen" in g:
                line += f"  chosen {g['chosen']:.3f} ({g['why']})"
            if g.get("coverage_now") is not None:
                line += f"  coverage now {100 * g['coverage_now']:.1f}%"
            if g.get("coverage_chosen") is not None:
                line += f", at chosen {100 * g['coverage_chosen']:.1f}%"
            print(line)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
