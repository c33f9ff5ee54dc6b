#!/usr/bin/env python3
"""Print the aggregated tracks that are wrong against a truth table, observation by observation.

    python scripts/bad_tracks.py RUN TRUTH [--threshold-m 0.5] [--all]

For every track with an observation whose aggregated error exceeds the threshold (only observations
the truth says have LiDAR returns of their own, unless ``--all``): the track's method, quality,
observation counts and bound, then per observation the truth (element, type, mount, size against
the prior, occluded fraction, own / foreground / background points in the box, true depth), what the
lift chose (depth source and quality, depth, reference, support points, bound, single-frame error)
and what the aggregation did with it (role, aggregated error). Reads the built-in sample's truth
columns where present. Elements are joined to the truth as ``te-label eval-3d`` joins them (by te_id, else
by 2D box), so detector runs work too. Used to find why the remaining bad tracks of issue 12 were wrong.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from te_label.consumers.evaluation.lift3d import assign_truth  # noqa: E402
from te_label.io.shards.reader import run_folder_shards  # noqa: E402
from te_label.pipeline.run_folder import AGGREGATE_DIR, RunFolder  # noqa: E402


def _own(t: dict) -> int:
    if t.get("num_points_in_box") is not None and t.get("num_other_points_in_box") is not None:
        return int(t["num_points_in_box"] - t["num_other_points_in_box"])
    return int(t.get("num_lidar_hits") or 0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("truth", type=Path)
    ap.add_argument("--threshold-m", type=float, default=0.5)
    ap.add_argument("--all", action="store_true", help="also observations without LiDAR returns of their own")
    args = ap.parse_args(argv)
    # eval-3d's join: by (frame, te_id), and by 2D box for elements whose te_id the truth does not know (a detector's)
    truth, _ = assign_truth(run_folder_shards(args.run)[1], pq.read_table(args.truth).to_pylist())
    frames = {}
    for f in run_folder_shards(args.run)[1]:
        for row in pq.read_table(f, columns=["frame_token", "tes"]).to_pylist():
            frames[row["frame_token"]] = {te["te_id"]: te for te in row["tes"] or ()}
    tracks: dict[tuple, list] = defaultdict(list)
    for f in RunFolder(args.run).table_files(AGGREGATE_DIR):
        for row in pq.read_table(f, columns=["frame_token", "scene_token", "timestamp_us", "tes"]).to_pylist():
            for te in row["tes"]:
                t = truth.get((row["frame_token"], te["te_id"]))
                if t is not None:
                    tracks[(row["scene_token"], te["track_id"])].append((row, te, frames[row["frame_token"]][te["te_id"]], t))
    bad_obs = 0
    for (scene, track_id), obs in tracks.items():
        err = [float(np.linalg.norm(np.subtract(te["agg_center_ego_m"], t["center_ego_m"]))) for _, te, _, t in obs]
        bad = [e > args.threshold_m and (args.all or _own(t) > 0) for e, (*_, t) in zip(err, obs)]
        if not any(bad):
            continue
        bad_obs += sum(bad)
        a = obs[0][1]
        print(
            f"\ntrack {track_id} scene {scene[:8]}: {a['method']}, {a['quality']}, {a['num_observations']} observations, "
            f"{a['num_supporting']} supporting, {a['num_lidar_supporting']} LiDAR; bound {a['error_bound_90_m']:.2f} m, "
            f"median error {np.median(err):.2f} m; elements {sorted({t.get('element_id') for *_, t in obs})}"
        )
        for (row, te, lifted, t), e in zip(obs, err):
            single = float(np.linalg.norm(np.subtract(lifted["center_ego_m"], t["center_ego_m"])))
            print(
                f"  t {row['timestamp_us'] / 1e6:.1f} s el {t.get('element_id')} {str(t.get('element_type', ''))[:14]:<14} "
                f"{str(t.get('mount', ''))[:6]:<6} size {t.get('size_ratio_to_prior', float('nan')):.2f} "
                f"occ {t.get('occluded_fraction', float('nan')):.2f} own/fg/bg {_own(t)}/{t.get('num_foreground_points', '-')}"
                f"/{t.get('num_background_points', '-')} z {t['depth_m']:.2f} | {lifted['depth_source']} "
                f"{lifted.get('depth_quality')} d {lifted['depth_m']:.2f} ref {lifted.get('reference_depth_m') or 0:.2f} "
                f"n {lifted['num_support_points']} bound {lifted.get('error_bound_90_m') or float('nan'):.2f} "
                f"err {single:.2f} | {te['role']} err {e:.2f}"
            )
    print(f"\n{bad_obs} observation(s) over {args.threshold_m} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
