"""Aggregation at scale: one scene of up to 1,000,000 elements (issue 19), time and peak memory.

``make bench-aggregate``; JSON in ``bench_out/bench_aggregate.json``.

    .venv/bin/python benchmarks/bench_aggregate.py [--elements 1000000] [--steps 1] [--json PATH]

The scene: ``--elements`` elements on a 2 m grid 20-80 m ahead of the ego, each observed in every
one of ``--steps`` (frame, camera) steps with 5 cm LiDAR-like noise (the generator of
tests/test_aggregate_scale.py, written vectorised here). The benchmark times the association of
the scene (``scene._associate``: k-d tree gating, the sparse assignment per connected component,
the per-track estimates, the merge pass), which is what grew with the elements of a scene, and
reports the process's peak resident memory (``ru_maxrss``) before and after it: the observations
themselves (the input, one Python object each) are the ``rss_before`` part, the association's
own is the difference. It checks the result: every element is one track of its own ``--steps``
observations. ``--long-log`` instead places each step's elements 30 m further (new elements every
step, as along a long drive): ``--elements`` per step, one track per observation, so the tracks
grow to elements x steps (``--elements 500 --steps 2000 --long-log``: 1,000,000 tracks).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time
from pathlib import Path

import numpy as np

from te_label.runs.aggregate.config import AggregateConfig
from te_label.runs.aggregate.estimate import Observation
from te_label.runs.aggregate.scene import AggregateStats, _associate


def _rss_mib() -> float:
    """The current resident set size (VmRSS) in MiB."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def observations(n: int, steps: int, seed: int = 0, long_log: bool = False) -> list[Observation]:
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    grid = np.stack(np.meshgrid(np.arange(side) * 2.0, np.arange(side) * 2.0), -1).reshape(-1, 2)[:n]
    truth = np.column_stack([20.0 + grid[:, 0] % 60.0, grid[:, 1] - side, 5.0 + grid[:, 0] // 60.0])
    out: list[Observation] = []
    for step in range(steps):
        origin = np.array([step * 1.0, 0.0, 1.5])
        seen = truth + rng.normal(0, 0.05, truth.shape) + (np.array([0.0, 0.0, 30.0 * step]) if long_log else 0.0)
        ray = seen - origin
        r = np.linalg.norm(ray, axis=1)
        d = ray / r[:, None]
        mono = seen + d * rng.normal(0, 2.0, (n, 1))
        for k in range(n):
            light = bool(k % 3)
            out.append(
                Observation(
                    index=len(out), step=step, frame_index=step, te_index=k, time_s=0.5 * step,
                    kind="light" if light else "sign", class_id=1 if light else 8, te_id=f"e{k}",
                    p_world=seen[k].copy(), p_mono_world=mono[k].copy(), origin_world=origin, dir_world=d[k].copy(),
                    range_m=float(r[k]), is_lidar=True, sigma_perp_m=0.05, sigma_along_m=0.1, sigma_mono_m=0.1 * float(r[k]),
                    sigma_assoc_along_m=0.1,
                )
            )  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--elements", type=int, default=1_000_000)
    ap.add_argument("--steps", type=int, default=1)
    ap.add_argument("--long-log", action="store_true", help="new elements every step (tracks grow with the steps)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    t0 = time.perf_counter()
    obs = observations(args.elements, args.steps, long_log=args.long_log)
    gen_s = time.perf_counter() - t0
    rss_before = _rss_mib()
    peak_before = _peak_rss_mib()
    t0, c0 = time.perf_counter(), time.process_time()
    stats = AggregateStats()
    tracks = _associate(obs, AggregateConfig(), stats)
    wall_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    peak = _peak_rss_mib()
    if args.long_log:
        ok = len(tracks) == len(obs) and all(len(t.obs) == 1 for t in tracks)
    else:
        ok = len(tracks) == args.elements and all(len(t.obs) == args.steps for t in tracks)
    result = {
        "benchmark": "aggregate",
        "elements": args.elements,
        "steps": args.steps,
        "long_log": args.long_log,
        "observations": len(obs),
        "tracks": len(tracks),
        "merges": stats.merges,
        "correct": ok,
        "generate_s": round(gen_s, 2),
        "associate_wall_s": round(wall_s, 2),
        "associate_cpu_s": round(cpu_s, 2),
        "cpu_us_per_observation": round(1e6 * cpu_s / max(1, len(obs)), 2),
        "rss_before_associate_mib": round(rss_before, 1),
        "peak_rss_before_associate_mib": round(peak_before, 1),
        "peak_rss_mib": round(peak, 1),
        "associate_peak_rss_growth_mib": round(peak - rss_before, 1),
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
    }
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    if not ok:
        raise SystemExit("the association did not give one track per element")


if __name__ == "__main__":
    main()
