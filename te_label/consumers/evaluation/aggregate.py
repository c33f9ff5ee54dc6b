"""The aggregate table against a truth table: 3D error single-frame vs aggregated, and track identity.

Truth: ``frame_token``, ``te_id``, ``center_ego_m`` (ego at camera time), optionally ``element_id``
(stable per physical element within a scene, e.g. the built-in sample's truth.parquet). Elements are
joined on (frame_token, te_id), or by 2D box where the ids are a detector's, as ``te-label eval-3d``
does (``te_label.consumers.evaluation.lift3d.assign_truth``). Range is the truth center's distance from the ego origin, binned like
``te-label eval-3d`` (0-15, 15-30, 30-60, 60+ m).

Every group reports the median, the p90 and the share over 0.5 m and over 2 m, single-frame and
aggregated; ``by_track`` does the same over tracks (a track's error: the median aggregated error of
its matched observations), so that one whole track placed metres off is visible.

Identity agreement: per scene, tracks and elements are matched one to one (Hungarian on the number
of observations they share); an observation agrees when its track is matched to its element. A
split track or a merge of two elements therefore costs the observations of the smaller part.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import pyarrow.parquet as pq

from te_label.consumers.evaluation.lift3d import (
    Matched,
    _truth_support,
    assign_truth,
    bound_calibration,
    element_key,
    format_bound_calibration,
    read_truth,
)
from te_label.foundation.errors import OutputError
from te_label.io.shards.reader import run_folder_shards
from te_label.pipeline.run_folder import AGGREGATE_DIR, RunFolder

RANGE_BINS_M = ((0.0, 15.0), (15.0, 30.0), (30.0, 60.0), (60.0, float("inf")))


def _bin_name(lo: float, hi: float) -> str:
    return f"{lo:.0f}-{hi:.0f}m" if hi != float("inf") else f"{lo:.0f}m+"


def _stats(single: list[float], agg: list[float]) -> dict:
    from te_label.consumers.evaluation.lift3d import tail_shares

    if not single:
        return {"n": 0, "single_median_m": None, "aggregated_median_m": None, "single_p90_m": None, "aggregated_p90_m": None}
    out = {
        "n": len(single),
        "single_median_m": float(np.median(single)),
        "aggregated_median_m": float(np.median(agg)),
        "single_p90_m": float(np.percentile(single, 90)),
        "aggregated_p90_m": float(np.percentile(agg, 90)),
    }
    out.update({f"single_{k}": v for k, v in tail_shares(single).items()})
    out.update({f"aggregated_{k}": v for k, v in tail_shares(agg).items()})
    return out


def _track_stats(errors: dict[tuple, list[float]], flagged: set[tuple]) -> dict:
    from te_label.consumers.evaluation.lift3d import tail_shares

    per_track = np.array([float(np.median(v)) for v in errors.values()])
    if per_track.size == 0:
        return {"n": 0}
    ok = np.array([k not in flagged for k in errors])
    out = {
        "n": int(per_track.size),
        "median_m": float(np.median(per_track)),
        "p90_m": float(np.percentile(per_track, 90)),
        **tail_shares(per_track),
        "flagged": int((~ok).sum()),
    }
    if ok.any() and (~ok).any():
        out["unflagged"] = {
            "n": int(ok.sum()),
            "median_m": float(np.median(per_track[ok])),
            "p90_m": float(np.percentile(per_track[ok], 90)),
            **tail_shares(per_track[ok]),
        }
    return out


def evaluate_aggregate(run_dir: str | Path, truth_path: str | Path) -> dict:
    """Errors by range bin and method, and identity agreement (when the truth has ``element_id``)."""
    return evaluate_aggregate_pooled([(run_dir, truth_path)])


def _aggregate_rows(run_dir: Path, truth_path: str | Path):
    """(aggregate row, its element, the element's truth row or None) over the run's aggregate tables."""
    rows = read_truth(
        truth_path,
        ("frame_token", "te_id", "center_ego_m"),
        ("element_id", "scene_token", "num_lidar_hits", "num_points_in_box", "num_other_points_in_box"),
    )
    files = RunFolder(run_dir).table_files(AGGREGATE_DIR)
    if not files:
        raise OutputError(f"no aggregate tables in {run_dir / AGGREGATE_DIR} (run te-label aggregate first)")
    truth, _ = assign_truth(run_folder_shards(run_dir)[1], rows)
    for f in files:
        for row in pq.read_table(f, columns=["frame_token", "scene_token", "tes"]).to_pylist():
            for te in row["tes"]:
                yield row, te, truth.get((row["frame_token"], str(te["te_id"])))


def evaluate_aggregate_pooled(pairs: Sequence[tuple[str | Path, str | Path]]) -> dict:
    """``evaluate_aggregate`` over several (run folder, truth table) pairs as one set.

    Samples are independent: with more than one pair, scenes (and so tracks and truth elements) are
    told apart by the pair's position, so that two samples' scene tokens never meet.
    """
    bins: dict[str, tuple[list, list]] = {_bin_name(lo, hi): ([], []) for lo, hi in RANGE_BINS_M}
    methods: dict[str, tuple[list, list]] = defaultdict(lambda: ([], []))
    contingency: dict[str, dict[tuple, int]] = defaultdict(lambda: defaultdict(int))
    track_errors: dict[tuple, list[float]] = defaultdict(list)
    flagged: set[tuple] = set()
    lidar_supported: tuple[list, list] = ([], [])
    within: dict[str, list[bool]] = {_bin_name(lo, hi): [] for lo, hi in RANGE_BINS_M}
    calibration: list[Matched] = []  # per observation: its track's method as the group, the aggregated error and bound
    track_bounds: dict[tuple, tuple[str, float]] = {}
    n_obs = unmatched = 0
    for k, (run_dir, truth_path) in enumerate(pairs):
        prefix = f"{k}/" if len(pairs) > 1 else ""
        for row, te, t in _aggregate_rows(Path(run_dir), truth_path):
            scene = prefix + row["scene_token"]
            if t is None:
                unmatched += 1
                continue
            n_obs += 1
            c = np.asarray(t["center_ego_m"])
            e_single = float(np.linalg.norm(np.asarray(te["center_ego_m"]) - c))
            e_agg = float(np.linalg.norm(np.asarray(te["agg_center_ego_m"]) - c))
            r = float(np.linalg.norm(c))
            for lo, hi in RANGE_BINS_M:
                if lo <= r < hi:
                    bins[_bin_name(lo, hi)][0].append(e_single)
                    bins[_bin_name(lo, hi)][1].append(e_agg)
                    if te.get("error_bound_90_m") is not None:
                        within[_bin_name(lo, hi)].append(e_agg <= te["error_bound_90_m"])
            if te.get("error_bound_90_m") is not None:
                el = element_key(t)
                track = f"{scene}:track:{te['track_id']}" if te["track_id"] is not None else None
                calibration.append(
                    Matched(
                        row["frame_token"], str(te["te_id"]), te["kind"], te["method"], e_agg, 0.0, r,
                        error_bound_90_m=te["error_bound_90_m"],
                        label_range_m=float(np.linalg.norm(te["agg_center_ego_m"])),
                        element=prefix + el if el is not None else track,
                    )
                )  # fmt: skip
            methods[te["method"]][0].append(e_single)
            methods[te["method"]][1].append(e_agg)
            if (_truth_support(t) or 0) > 0:
                lidar_supported[0].append(e_single)
                lidar_supported[1].append(e_agg)
            if te["track_id"] is not None:
                key = (scene, te["track_id"])
                track_errors[key].append(e_agg)
                if te.get("error_bound_90_m") is not None:
                    track_bounds[key] = (te["method"], float(te["error_bound_90_m"]))
                if te.get("quality") == "inconsistent":
                    flagged.add(key)
            if "element_id" in t and te["track_id"] is not None:
                contingency[scene][(te["track_id"], t["element_id"])] += 1
    all_single = [e for s, _ in bins.values() for e in s]
    all_agg = [e for _, a in bins.values() for e in a]
    report = {
        "matched": n_obs,
        "unmatched_aggregate_elements": unmatched,
        "overall": _stats(all_single, all_agg),
        "by_range": {k: _stats(*v) for k, v in bins.items()},
        "by_method": {k: _stats(*v) for k, v in sorted(methods.items())},
        "by_track": _track_stats(track_errors, flagged),
    }
    if lidar_supported[0]:
        report["lidar_supported"] = _stats(*lidar_supported)
    if any(within.values()):  # the share of aggregated errors within the stated 90% bound, per range bin
        report["within_bound_90_by_range"] = {k: (float(np.mean(v)) if v else None) for k, v in within.items()}
    if calibration:  # the same per track method and range bin (observations), and per track
        report["bound_calibration"] = bound_calibration(calibration)
        per_track: dict[str, list[bool]] = defaultdict(list)
        for key, (method, bound) in track_bounds.items():
            per_track[method].append(float(np.median(track_errors[key])) <= bound)
        report["bound_calibration_by_track"] = {
            m: {"n": len(v), "within_bound_90": float(np.mean(v))} for m, v in sorted(per_track.items())
        }
    if contingency:
        report["identity"] = _identity(contingency)
    return report


def _identity(contingency: dict[str, dict[tuple, int]]) -> dict:
    from scipy.optimize import linear_sum_assignment

    total = agree = 0
    tracks = elements = 0
    for pairs in contingency.values():
        t_ids = sorted({t for t, _ in pairs})
        e_ids = sorted({e for _, e in pairs})
        m = np.zeros((len(t_ids), len(e_ids)))
        for (t, e), n in pairs.items():
            m[t_ids.index(t), e_ids.index(e)] = n
        rows, cols = linear_sum_assignment(-m)
        agree += int(m[rows, cols].sum())
        total += int(m.sum())
        tracks += len(t_ids)
        elements += len(e_ids)
    return {"observations": total, "agreement": agree / total if total else None, "tracks": tracks, "elements": elements}


def format_report(report: dict) -> str:
    def fmt(v: Optional[float]) -> str:
        return "-" if v is None else f"{v:.3f}"

    def pct(v: Optional[float]) -> str:
        return "-" if v is None else f"{100 * v:.1f}%"

    lines = [
        f"{'group':<16}{'n':>6}{'single med':>12}{'agg med':>10}{'single p90':>12}{'agg p90':>10}"
        f"{'single >0.5':>13}{'agg >0.5':>10}{'single >2':>11}{'agg >2':>8}"
    ]
    groups = [
        ("all", report["overall"]),
        *(([("lidar-supported", report["lidar_supported"])]) if "lidar_supported" in report else []),
        *report["by_range"].items(),
        *report["by_method"].items(),
    ]
    for name, s in groups:
        lines.append(
            f"{name:<16}{s['n']:>6}{fmt(s['single_median_m']):>12}{fmt(s['aggregated_median_m']):>10}"
            f"{fmt(s['single_p90_m']):>12}{fmt(s['aggregated_p90_m']):>10}"
            f"{pct(s.get('single_share_over_0.5m')):>13}{pct(s.get('aggregated_share_over_0.5m')):>10}"
            f"{pct(s.get('single_share_over_2m')):>11}{pct(s.get('aggregated_share_over_2m')):>8}"
        )
    cal = report.get("within_bound_90_by_range")
    if cal:
        lines.append("aggregated errors within the 90% bound: " + ", ".join(f"{k} {pct(v)}" for k, v in cal.items()))
    if report.get("bound_calibration"):
        lines += format_bound_calibration(
            report["bound_calibration"], "  per track method and range bin of the label (observations; calibrated: ~90% each; n):"
        )
        lines.append(
            "  per track: "
            + ", ".join(f"{m} {pct(c['within_bound_90'])} ({c['n']})" for m, c in report["bound_calibration_by_track"].items())
        )
    t = report.get("by_track", {})
    if t.get("n"):
        lines.append(
            f"per track ({t['n']} tracks, {t['flagged']} flagged inconsistent): median {fmt(t['median_m'])} m, "
            f"p90 {fmt(t['p90_m'])} m, > 0.5 m {pct(t['share_over_0.5m'])}, > 2 m {pct(t['share_over_2m'])}"
        )
        u = t.get("unflagged")
        if u:
            lines.append(
                f"  unflagged tracks ({u['n']}): median {fmt(u['median_m'])} m, p90 {fmt(u['p90_m'])} m, "
                f"> 0.5 m {pct(u['share_over_0.5m'])}, > 2 m {pct(u['share_over_2m'])}"
            )
    if "identity" in report:
        i = report["identity"]
        lines.append(
            f"identity: {fmt(i['agreement'])} of {i['observations']} observations agree "
            f"({i['tracks']} tracks, {i['elements']} elements)"
        )
    return "\n".join(lines)


__all__ = ["evaluate_aggregate", "evaluate_aggregate_pooled", "format_report", "RANGE_BINS_M"]
