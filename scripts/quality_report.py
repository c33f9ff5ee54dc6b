#!/usr/bin/env python3
"""Label quality on fresh realistic samples, pooled: the figures a planner's user should see.

    python scripts/quality_report.py WORK [--seeds 30] [--frames 800] [--json F] [--markdown F]

For each seed it draws the built-in realistic sample (``te-label sample WORK/s<seed>/sample``),
labels it with the default pipeline (``pipelines/nuscenes.yaml``: OpenLane-V2 boxes, size-prior
reference, ``robust`` fusion), re-lifts it with the baselines (``te-label eval-3d --fusion
reference,lidar-median``: RUN/fusion/<rule>) and aggregates every rule's labels (``te-label
aggregate``). Every step is a real ``te-label`` process and is skipped where its output exists, so
an interrupted report resumes. Then, over all seeds as one set (each sample's elements kept apart):

- per rule, the LiDAR-supported elements (the truth's element has returns of its own in its box):
  median / p90 / share over 0.5 m / over 2 m, single-frame and after aggregation, and per track;
- for the default rule, the same per depth source and per range bin, the monocular elements'
  relative depth error, and the calibration of the 90% bound per depth source (single-frame) or track
  method (aggregated) and range bin, with each cell's elements, 95% interval and verdict
  (``te_label.consumers.evaluation.lift3d.bound_calibration``), and of the single-frame LiDAR labels by
  where their surface lies against the reference (``bound_calibration_by_reference``);
- with ``--detector``, the same tails and calibration for labels lifted from the built-in detector's
  boxes (``pipelines/detect.yaml``: its box-centre error in the bounds) instead of the annotated ones.

Seeds 1 and 4-14 are those the bounds were fitted on (``scripts/fit_bound_calibration.py``): report
on others. ``make quality`` runs seed 30 x 800 frames (80 scenes; ~3 minutes on two cores).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Optional

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from te_label.consumers.evaluation.aggregate import evaluate_aggregate_pooled  # noqa: E402
from te_label.consumers.evaluation.lift3d import (  # noqa: E402
    evaluate_pooled,
    format_bound_calibration,
    miscalibrated_cells,
)

RULES = ("robust", "reference", "lidar-median")
DETECTOR = "robust, detector boxes"  # --detector: the built-in detector's boxes instead of the annotated ones
FIT_SEEDS = {1, *range(4, 15)}


def _te_label() -> list[str]:
    beside = Path(sys.executable).with_name("te-label")
    found = str(beside) if beside.exists() else shutil.which("te-label")
    if found is None:
        raise SystemExit("te-label is not installed (make env)")
    return [found]


def _call(*args: object, log: Path) -> None:
    cmd = _te_label() + [str(a) for a in args]
    with log.open("a") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=REPO)
    if proc.returncode != 0:
        raise SystemExit(f"te-label {cmd[1]} failed (exit {proc.returncode}): see {log}")


def label_seed(work: Path, seed: int, frames: int, detector: bool = False) -> dict[str, Path]:
    """The sample of one seed, labelled with every rule and aggregated: rule -> run folder (and 'truth'); with
    ``detector`` also labelled from the built-in detector's boxes (``pipelines/detect.yaml``) as 'detector'."""
    d = work / f"s{seed}"
    d.mkdir(parents=True, exist_ok=True)
    log = d / "log.txt"
    sample, run = d / "sample", d / "run"
    truth = sample / "truth.parquet"
    if not truth.exists():
        _call("sample", sample, "--seed", seed, "--frames", frames, "--realism", "realistic", "--overwrite", log=log)
    if not (run / "run.json").exists():
        _call(
            "run", "--pipeline", REPO / "pipelines" / "nuscenes.yaml", "--dataroot", sample / "nuscenes",
            "--openlanev2", sample / "openlanev2", "--out", run, "--no-progress", log=log,
        )  # fmt: skip
    runs = {"robust": run, **{rule: run / "fusion" / rule for rule in RULES[1:]}}
    if any(not (p / "run.json").exists() for p in runs.values()):
        _call("eval-3d", run, "--truth", truth, "--fusion", ",".join(RULES[1:]), log=log)
    if detector:
        runs[DETECTOR] = d / "run-detector"
        if not (runs[DETECTOR] / "run.json").exists():
            _call(
                "run", "--pipeline", REPO / "pipelines" / "detect.yaml", "--dataroot", sample / "nuscenes",
                "--out", runs[DETECTOR], "--no-progress", log=log,
            )  # fmt: skip
    for p in runs.values():
        if not (p / "aggregate.json").exists():
            _call("aggregate", p, log=log)
    return {**runs, "truth": truth}


def report(labelled: list[dict[str, Path]], seeds: list[int], frames: int) -> dict:
    out: dict = {"seeds": seeds, "frames_per_seed": frames, "rules": {}}
    for rule in [r for r in (*RULES, DETECTOR) if r in labelled[0]]:
        pairs = [(lab[rule], lab["truth"]) for lab in labelled]
        single, agg = evaluate_pooled(pairs), evaluate_aggregate_pooled(pairs)
        out["rules"][rule] = {"single_frame": single, "aggregated": agg}
    return out


def _pct(v: Optional[float]) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


def _m(v: Optional[float]) -> str:
    return "-" if v is None else f"{v:.3f}"


def markdown(r: dict) -> str:
    seeds = ", ".join(str(s) for s in r["seeds"])
    lines = [
        f"Realistic sample, seeds {seeds} x {r['frames_per_seed']} frames (pooled), LiDAR-supported elements:",
        "median / p90 / share over 0.5 m / over 2 m",
        "",
        "| rule | n | single-frame | after aggregation | per track (all tracks) |",
        "|---|---|---|---|---|",
    ]
    for rule, v in r["rules"].items():
        s = v["single_frame"]["by_truth_lidar_support"]["supported"]
        a, t = v["aggregated"].get("lidar_supported", {}), v["aggregated"]["by_track"]
        lines.append(
            f"| `{rule}` | {s['n']} | {_m(s['median_error_m'])} / {_m(s['p90_error_m'])} m / "
            f"{_pct(s['share_over_0.5m'])} / {_pct(s['share_over_2m'])} | "
            f"{_m(a.get('aggregated_median_m'))} / {_m(a.get('aggregated_p90_m'))} m / "
            f"{_pct(a.get('aggregated_share_over_0.5m'))} / {_pct(a.get('aggregated_share_over_2m'))} | "
            f"{t['n']} tracks: {_m(t.get('median_m'))} / {_m(t.get('p90_m'))} m / {_pct(t.get('share_over_0.5m'))} / "
            f"{_pct(t.get('share_over_2m'))}, {t.get('flagged', 0)} flagged |"
        )
    d = r["rules"]["robust"]
    single, agg = d["single_frame"], d["aggregated"]
    lines += ["", "`robust` per group (all elements; single-frame | aggregated):", ""]
    lines += ["| group | n | single-frame | aggregated |", "|---|---|---|---|"]
    for name, s in [("all", single["overall"])] + [
        (f"{g[3:]}={k}", s) for g in ("by_depth_source", "by_range") for k, s in single[g].items()
    ]:
        a = agg["overall"] if name == "all" else agg["by_range"].get(name.split("=", 1)[1], {})
        agg_cell = (
            f"{_m(a.get('aggregated_median_m'))} / {_m(a.get('aggregated_p90_m'))} m / "
            f"{_pct(a.get('aggregated_share_over_0.5m'))} / {_pct(a.get('aggregated_share_over_2m'))}"
            if a and not name.startswith("depth_source")
            else ""
        )
        lines.append(
            f"| {name} | {s['n']} | {_m(s.get('median_error_m'))} / {_m(s.get('p90_error_m'))} m / "
            f"{_pct(s.get('share_over_0.5m'))} / {_pct(s.get('share_over_2m'))} | {agg_cell} |"
        )
    mono = single["by_depth_source"].get("mono")
    if mono and mono.get("n"):
        lines += [
            "",
            f"Monocular (no LiDAR chosen) single-frame elements: {mono['n']}, relative depth error median "
            f"{_pct(mono['median_rel_depth_error'])}, p90 {_pct(mono['p90_rel_depth_error'])}.",
        ]
    lines += [""] + format_bound_calibration(
        single["bound_calibration"], "Single-frame 90% bound, per depth source and range bin:"
    )
    if single.get("bound_calibration_by_reference"):
        lines += format_bound_calibration(
            single["bound_calibration_by_reference"],
            "Single-frame LiDAR labels by z = log(depth / reference) / the reference's sigma:",
        )
    lines += format_bound_calibration(agg["bound_calibration"], "Aggregated 90% bound, per track method and range bin:")
    det = r["rules"].get(DETECTOR)
    if det:
        lines += format_bound_calibration(det["single_frame"]["bound_calibration"], f"`{DETECTOR}`: single-frame 90% bound:")
        lines += format_bound_calibration(det["aggregated"]["bound_calibration"], f"`{DETECTOR}`: aggregated 90% bound:")
    return "\n".join(lines) + "\n"


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("work", type=Path, help="folder for the samples and runs (resumable)")
    p.add_argument("--seeds", default="30", help="comma-separated sample seeds (default 30)")
    p.add_argument("--frames", type=int, default=800, help="keyframes per seed (10 per scene)")
    p.add_argument("--json", type=Path, help="write the pooled reports as JSON here")
    p.add_argument("--markdown", type=Path, help="write the tables here (also printed)")
    p.add_argument("--detector", action="store_true", help="also label each sample from the built-in detector's boxes")
    a = p.parse_args(argv)
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    if not seeds or a.frames < 1:
        p.error("give at least one seed (--seeds) and one frame (--frames)")
    if FIT_SEEDS & set(seeds):
        print(f"note: seeds {sorted(FIT_SEEDS & set(seeds))} are among those the bounds were fitted on", file=sys.stderr)
    labelled = [label_seed(a.work, s, a.frames, a.detector) for s in seeds]
    r = report(labelled, seeds, a.frames)
    text = markdown(r)
    print(text, end="")
    if a.markdown:
        a.markdown.write_text(text)
    if a.json:
        a.json.write_text(json.dumps(r, indent=1, sort_keys=True))
    for rule in [k for k in ("robust", DETECTOR) if k in r["rules"]]:
        bad = miscalibrated_cells(r["rules"][rule]["single_frame"]["bound_calibration"])
        bad += miscalibrated_cells(r["rules"][rule]["aggregated"]["bound_calibration"])
        print(f"miscalibrated cells ({rule}): {', '.join(bad) if bad else 'none'}")
        by_ref = miscalibrated_cells(r["rules"][rule]["single_frame"].get("bound_calibration_by_reference", {}))
        print(f"  and by agreement with the reference ({rule}, single-frame LiDAR): {', '.join(by_ref) if by_ref else 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
