"""3D center error of lifted traffic elements against a truth table, and fusion-method comparisons.

Truth: a Parquet table with ``frame_token``, ``te_id``, ``center_ego_m`` (ego frame at camera
time) and ``depth_m`` (camera z), e.g. the built-in sample's ``truth.parquet``; optional columns
``has_background_points`` (the box holds points of a surface behind the element) add a group, and
``num_lidar_hits`` (the element's own LiDAR returns; ``num_points_in_box - num_other_points_in_box``, those
that project into its box, where the truth has them) the group of LiDAR-supported elements.
Elements that carry a 90% error bound (``error_bound_90_m``, the ``robust`` fusion rule) are
checked against it: ``within_bound_90`` per group is the share of errors at or under the bound,
about 0.9 when the bound is calibrated.
Elements are matched by (frame_token, te_id); a prediction whose te_id the truth does not know
(a detector's ``CAM_FRONT:3``) is matched by its 2D box instead, when the truth has boxes
(``camera``, ``x_min_px`` ... ``y_max_px``): one-to-one within the frame and camera, in score
order, to the unmatched truth box of highest IoU >= ``BOX_MATCH_IOU`` (any class: this measures
the 3D error, the detector's classes are eval-detect's business). Range is the truth center's
distance from the ego origin. Groups: depth source, class kind, range bin (0-15, 15-30, 30-60, 60+ m).

Medians hide what hurts a planner (a label 5 m off is a wrong label): every group reports the
median, the p90 and the share of elements over 0.5 m and over 2 m (``TAIL_THRESHOLDS_M``).

Comparisons (``compare``): several runs (each labelled by its fusion method, from the shard
metadata) or one run re-lifted with each method of a list (``te_label.runs.fusion.fusion_variants``). Output: a table,
a JSON report, and a PNG plot of the error against range per method (``plot_error_vs_range``).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator, Mapping, Optional, Sequence

import numpy as np
import pyarrow.parquet as pq

from te_label.foundation.errors import ConfigError, OutputError
from te_label.foundation.geometry.boxes import iou_matrix
from te_label.io.shards.reader import read_shard_metadata, shard_files

RANGE_BINS_M = ((0.0, 15.0), (15.0, 30.0), (30.0, 60.0), (60.0, float("inf")))
BOX_MATCH_IOU = 0.5
TAIL_THRESHOLDS_M = (0.5, 2.0)
_TRUTH_BOX = ("camera", "x_min_px", "y_min_px", "x_max_px", "y_max_px")


@dataclass(frozen=True)
class Matched:
    frame_token: str
    te_id: str
    kind: str
    depth_source: str
    error_m: float
    rel_depth_error: float
    range_m: float
    has_background_points: Optional[bool] = None
    truth_lidar_hits: Optional[int] = None  # the element's own returns in the sweep (truth), when known
    error_bound_90_m: Optional[float] = None  # the element's stated 90% bound, when the shard has one
    label_range_m: Optional[float] = None  # the labelled center's distance from the ego origin (what a user sees)
    element: Optional[str] = (
        None  # the truth element (scene:element_id) when the truth names it: frames of one are not independent
    )
    # log(depth / reference depth) in units of the reference's declared sigma (reference_sigmas), when it had one
    reference_z: Optional[float] = None


def range_bin_name(lo: float, hi: float) -> str:
    return f"{lo:.0f}-{hi:.0f}m" if hi != float("inf") else f"{lo:.0f}m+"


def read_truth(truth_path: str | Path, required: Sequence[str], optional: Sequence[str] = ()) -> list[dict]:
    truth_file = Path(truth_path)
    if not truth_file.is_file():
        raise ConfigError(f"truth table does not exist: {truth_file}")
    names = set(pq.read_schema(truth_file).names)
    missing = set(required) - names
    if missing:
        raise ConfigError(f"truth table {truth_file} lacks column(s) {sorted(missing)}")
    cols = list(required) + [c for c in optional if c in names] + (list(_TRUTH_BOX) if set(_TRUTH_BOX) <= names else [])
    return pq.read_table(truth_file, columns=list(dict.fromkeys(cols))).to_pylist()


def _rows_with_truth(
    shards: str | Path | Sequence[Path], truth: list[dict]
) -> Iterator[tuple[dict, list[tuple[dict, Optional[dict]]]]]:
    """Each frame labelled ok, with its lifted elements paired to their truth rows (None: no match).

    By te_id first; the rest by 2D box (see the module text) when the truth has boxes. One read per shard.
    """
    by_key = {(t["frame_token"], str(t["te_id"])): t for t in truth}
    has_boxes = bool(truth) and all(c in truth[0] for c in _TRUTH_BOX)
    by_frame: dict[str, list[dict]] = {}
    for t in truth:
        by_frame.setdefault(t["frame_token"], []).append(t)
    files = shard_files(shards)
    if not files:
        raise OutputError(f"no shards in {shards}")
    for f in files:
        cols = ["frame_token", "status", "tes"] + (["unlifted"] if "unlifted" in pq.read_schema(f).names else [])
        for row in pq.read_table(f, columns=cols).to_pylist():
            if row["status"] != "ok":
                continue
            pairs = [(te, by_key.get((row["frame_token"], te["te_id"]))) for te in row["tes"]]
            if has_boxes and any(t is None for _, t in pairs):
                pairs = _match_boxes(pairs, by_frame.get(row["frame_token"], []))
            yield row, pairs


def assign_truth(shards: str | Path | Sequence[Path], truth: list[dict]) -> tuple[dict[tuple[str, str], dict], set[str]]:
    """(frame_token, te_id) of each lifted element -> its truth row, and the frames labelled ok."""
    assigned: dict[tuple[str, str], dict] = {}
    labelled: set[str] = set()
    for row, pairs in _rows_with_truth(shards, truth):
        labelled.add(row["frame_token"])
        assigned.update({(row["frame_token"], te["te_id"]): t for te, t in pairs if t is not None})
    return assigned, labelled


def _match(shards: str | Path | Sequence[Path], truth_path: str | Path) -> tuple[list[Matched], int, int, int]:
    truth = read_truth(
        truth_path,
        ("frame_token", "te_id", "center_ego_m", "depth_m"),
        ("has_background_points", "num_lidar_hits", "num_points_in_box", "num_other_points_in_box", "scene_token", "element_id"),
    )
    matched: list[Matched] = []
    labelled_frames: set[str] = set()
    unmatched = unlifted = 0
    for row, pairs in _rows_with_truth(shards, truth):
        labelled_frames.add(row["frame_token"])
        unlifted += len(row.get("unlifted") or ())
        for te, t in pairs:
            if t is None:
                unmatched += 1
                continue
            p, q = np.asarray(te["center_ego_m"]), np.asarray(t["center_ego_m"])
            matched.append(
                Matched(
                    row["frame_token"],
                    te["te_id"],
                    te["kind"],
                    te["depth_source"],
                    float(np.linalg.norm(p - q)),
                    abs(te["depth_m"] - t["depth_m"]) / t["depth_m"],
                    float(np.linalg.norm(q)),
                    t.get("has_background_points"),
                    _truth_support(t),
                    te.get("error_bound_90_m"),
                    float(np.linalg.norm(p)),
                    element_key(t),
                    reference_sigmas(te),
                )
            )
    n_truth = sum(1 for t in truth if t["frame_token"] in labelled_frames)
    return matched, n_truth, unmatched, unlifted


def _truth_support(t: dict) -> Optional[int]:
    """The element's own LiDAR returns that project into its box (the sample's truth), else its returns in the sweep."""
    if t.get("num_points_in_box") is not None and t.get("num_other_points_in_box") is not None:
        return int(t["num_points_in_box"] - t["num_other_points_in_box"])
    return t.get("num_lidar_hits")


def element_key(t: dict) -> Optional[str]:
    """``scene_token:element_id`` of a truth row that names its element (the sample's truth does), else None."""
    if t.get("element_id") is None:
        return None
    return f"{t.get('scene_token')}:{t['element_id']}"


def _box_iou(a: dict, t: dict) -> float:
    keys = ("x_min_px", "y_min_px", "x_max_px", "y_max_px")
    return float(iou_matrix([a[k] for k in keys], [t[k] for k in keys])[0, 0])


def _match_boxes(pairs: list[tuple[dict, Optional[dict]]], frame_truth: list[dict]) -> list[tuple[dict, Optional[dict]]]:
    """Predictions without a te_id match get the free truth element of their camera with the best box IoU."""
    taken = {id(t) for _, t in pairs if t is not None}
    out = list(pairs)
    order = sorted((i for i, (_, t) in enumerate(pairs) if t is None), key=lambda i: -(pairs[i][0].get("score") or 0.0))
    for i in order:
        te = pairs[i][0]
        best, choice = BOX_MATCH_IOU, None
        for t in frame_truth:
            if id(t) in taken or t["camera"] != te["camera"]:
                continue
            v = _box_iou(te["box"], t)
            if v >= best:
                best, choice = v, t
        if choice is not None:
            taken.add(id(choice))
            out[i] = (te, choice)
    return out


def _stats(items: list[Matched]) -> dict:
    if not items:
        return {"n": 0}
    err = np.array([m.error_m for m in items])
    rel = np.array([m.rel_depth_error for m in items])
    return {
        "n": len(items),
        "median_error_m": float(np.median(err)),
        "p90_error_m": float(np.percentile(err, 90)),
        "median_rel_depth_error": float(np.median(rel)),
        "p90_rel_depth_error": float(np.percentile(rel, 90)),
        **tail_shares(err),
        **_calibration(items),
    }


def _calibration(items: list[Matched]) -> dict:
    """``within_bound_90``: the share of errors at or under the elements' stated 90% bound (those that have one)."""
    pairs = [(m.error_m, m.error_bound_90_m) for m in items if m.error_bound_90_m is not None]
    if not pairs:
        return {}
    e, b = np.array(pairs).T
    return {"with_bound": len(pairs), "within_bound_90": float(np.mean(e <= b)), "median_bound_90_m": float(np.median(b))}


CALIBRATION_BAND = (0.85, 0.95)  # "about 90%": the share of errors within a 90% bound a cell should show
_BOOTSTRAP = 2000


def _exact_interval(k: float, n: float, level: float = 0.95) -> tuple[float, float]:
    """Clopper-Pearson interval of a share ``k / n`` (beta quantiles; ``k`` may be fractional)."""
    from scipy.stats import beta

    a = (1.0 - level) / 2
    lo = 0.0 if k <= 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k >= n else float(beta.ppf(1 - a, k + 1, n - k))
    return lo, hi


def _cell(within: np.ndarray, units: list) -> dict:
    """One calibration cell: the share within the bound and its 95% interval over independent units.

    Observations of one truth element are not independent (its size against the prior, its surface
    and what stands behind it are the same in every frame), so the interval is over the cell's
    elements: the wider of a bootstrap over elements (each resampled with all its observations) and
    the exact (Clopper-Pearson) interval of the share with the elements as the sample size. The
    bootstrap alone has no spread where all or all but one element give the same answer (a share
    near 0 or 1); the exact interval alone ignores how unevenly the elements' frames fall.
    """
    n = int(within.size)
    share = float(within.mean())
    keys = sorted(set(units), key=str)
    index = {k: i for i, k in enumerate(keys)}
    u = np.array([index[k] for k in units])
    hits = np.bincount(u, weights=within.astype(np.float64), minlength=len(keys))
    sizes = np.bincount(u, minlength=len(keys)).astype(np.float64)
    lo, hi = _exact_interval(share * len(keys), len(keys))
    if 0.0 < share < 1.0 and len(keys) > 1:
        draw = np.random.default_rng(0).integers(0, len(keys), size=(_BOOTSTRAP, len(keys)))
        shares = hits[draw].sum(axis=1) / sizes[draw].sum(axis=1)
        b_lo, b_hi = np.percentile(shares, [2.5, 97.5])
        lo, hi = min(lo, float(b_lo)), max(hi, float(b_hi))
    band_lo, band_hi = CALIBRATION_BAND
    if band_lo <= share <= band_hi:
        verdict = "in band"
    elif hi < band_lo:
        verdict = "under-covered"
    elif lo > band_hi:
        verdict = "over-covered"
    else:
        verdict = "consistent"  # outside the band, but within what the cell's few elements can tell
    return {"n": n, "within_bound_90": share, "elements": len(keys), "interval_95": [lo, hi], "verdict": verdict}


def bound_calibration(matched: list[Matched]) -> dict:
    """Per depth source (``lidar``, ``mono``) and range bin: elements with a bound, and the share within it.

    The bin is the label's own range (``label_range_m``, the truth's where a caller has no other): a
    user filtering labels at 70 m by their bound has only the label, and binning by the truth's range
    would select, among monocular elements, those whose depth came out short. Calibrated means about
    0.9 in every cell (``CALIBRATION_BAND``, 0.85-0.95). A cell also gives its independent elements,
    the share's 95% interval over them (``_cell``) and a verdict: ``in band``; ``consistent`` (outside
    the band, but the interval reaches it: the cell's elements are too few to tell); ``under-covered``
    or ``over-covered`` (the whole interval below or above the band: the bound is miscalibrated there).
    """
    out: dict = {}
    for source in sorted({m.depth_source for m in matched if m.error_bound_90_m is not None}):
        cells = {}
        for lo, hi in RANGE_BINS_M:
            group = [
                m
                for m in matched
                if m.depth_source == source
                and m.error_bound_90_m is not None
                and lo <= (m.range_m if m.label_range_m is None else m.label_range_m) < hi
            ]
            cells[range_bin_name(lo, hi)] = _cell_of(group)
        out[source] = cells
    return out


# z = log(depth / reference) / sigma: a surface in front of the reference by over one sigma (an occluder, a
# pole), agreeing within one, behind it but inside its 90% interval, beyond that interval (behind)
REFERENCE_Z_BINS = (("z<-1", -np.inf, -1.0), ("-1..1", -1.0, 1.0), ("1..1.64", 1.0, 1.645), ("z>1.64", 1.645, np.inf))


@functools.cache
def _reference_sigma_log(source: str) -> float:
    """The declared ``reference_sigma_log`` of the backend registered as ``source`` (the shard's
    ``reference_source`` is the backend's name), read as the lift reads it; the lift's default otherwise."""
    from te_label.stages.depth import depth_backend_class
    from te_label.stages.lift.robust import DEFAULT_REFERENCE_SIGMA_LOG, reference_sigma_log

    try:
        return reference_sigma_log(depth_backend_class(source))
    except (ConfigError, ImportError):
        return DEFAULT_REFERENCE_SIGMA_LOG


def reference_sigmas(te: Mapping) -> Optional[float]:
    """log(depth / reference depth) of a lifted element over its reference backend's declared sigma
    (``reference_sigma_log``: 0.30 for the size prior, 0.25 for the networks), None without a reference."""
    ref, depth = te.get("reference_depth_m"), te.get("depth_m")
    if not ref or not depth or ref <= 0 or depth <= 0:
        return None
    return float(np.log(depth / ref) / _reference_sigma_log(str(te.get("reference_source"))))


def bound_calibration_by_reference(matched: list[Matched]) -> dict:
    """LiDAR labels by where their surface lies against the reference (``REFERENCE_Z_BINS``): the share within
    the 90% bound, as ``bound_calibration``'s cells. The bound's factors are fitted per range bin; this slice
    shows whether a surface far from the reference (an occluder, a wall behind) is as well bounded."""
    group = [m for m in matched if m.depth_source == "lidar" and m.error_bound_90_m is not None and m.reference_z is not None]
    cells: dict = {}
    for name, lo, hi in REFERENCE_Z_BINS:
        cells[name] = _cell_of([m for m in group if lo <= m.reference_z < hi])  # type: ignore[operator]
    return {"lidar": cells} if group else {}


def _cell_of(group: list[Matched]) -> dict:
    """``_cell`` of labels that all have a bound (an empty cell says so); a label without an element is its own unit."""
    if not group:
        return {"n": 0, "within_bound_90": None}
    within = np.array([m.error_m <= m.error_bound_90_m for m in group])  # type: ignore[operator]
    return _cell(within, [m.element if m.element is not None else ("observation", i) for i, m in enumerate(group)])


def miscalibrated_cells(calibration: dict) -> list[str]:
    """``group range-bin`` of every cell whose whole 95% interval lies outside the band."""
    return [
        f"{group} {b}"
        for group, cells in calibration.items()
        for b, c in cells.items()
        if c.get("verdict") in ("under-covered", "over-covered")
    ]


def format_bound_calibration(calibration: dict, title: str) -> list[str]:
    """Lines: per group, the share of errors within the 90% bound per range bin, its 95% interval over
    the cell's elements, the observations and elements, and the verdict where it is not ``in band``."""

    def cell(c: dict) -> str:
        share = c["within_bound_90"]
        if share is None:
            return f"- ({c['n']})"
        text = f"{100 * share:.1f}%"
        if "interval_95" in c:
            lo, hi = c["interval_95"]
            text += f" [{100 * lo:.0f}-{100 * hi:.0f}] ({c['n']}; {c['elements']} el)"
            if c["verdict"] != "in band":
                text += f" {c['verdict']}"
        else:
            text += f" ({c['n']})"
        return text

    lines = [title]
    for group, cells in calibration.items():
        lines.append(f"  {group:<14}" + ", ".join(f"{b} {cell(c)}" for b, c in cells.items()))
    bad = miscalibrated_cells(calibration)
    lo, hi = CALIBRATION_BAND
    lines.append(
        f"  cells whose 95% interval lies outside {100 * lo:.0f}-{100 * hi:.0f}%: " + (", ".join(bad) if bad else "none")
    )
    return lines


def tail_shares(errors_m) -> dict:
    """``share_over_0.5m`` / ``share_over_2m``: the share of errors above each of ``TAIL_THRESHOLDS_M``."""
    e = np.asarray(errors_m, dtype=np.float64)
    return {f"share_over_{t:g}m": (float(np.mean(e > t)) if e.size else None) for t in TAIL_THRESHOLDS_M}


def report_of(matched: list[Matched], n_truth: int, unmatched: int, unlifted: int = 0) -> dict:
    report = {
        "truth_elements": n_truth,
        "matched": len(matched),
        "unmatched_predictions": unmatched,
        "unlifted": unlifted,
        "overall": _stats(matched),
        "by_depth_source": {
            s: _stats([m for m in matched if m.depth_source == s]) for s in sorted({m.depth_source for m in matched})
        },
        "by_kind": {k: _stats([m for m in matched if m.kind == k]) for k in sorted({m.kind for m in matched})},
        "by_range": {},
    }
    for lo, hi in RANGE_BINS_M:
        report["by_range"][range_bin_name(lo, hi)] = _stats([m for m in matched if lo <= m.range_m < hi])
    if any(m.truth_lidar_hits is not None for m in matched):
        report["by_truth_lidar_support"] = {
            "supported": _stats([m for m in matched if (m.truth_lidar_hits or 0) > 0]),
            "unsupported": _stats([m for m in matched if m.truth_lidar_hits == 0]),
        }
    if any(m.error_bound_90_m is not None for m in matched):
        report["bound_calibration"] = bound_calibration(matched)
        by_reference = bound_calibration_by_reference(matched)
        if by_reference:
            report["bound_calibration_by_reference"] = by_reference
    if any(m.has_background_points is not None for m in matched):
        report["by_background_points"] = {
            "with": _stats([m for m in matched if m.has_background_points]),
            "without": _stats([m for m in matched if m.has_background_points is False]),
        }
    return report


def evaluate(shards: str | Path | Sequence[Path], truth_path: str | Path) -> dict:
    matched, n_truth, unmatched, unlifted = _match(shards, truth_path)
    return report_of(matched, n_truth, unmatched, unlifted)


def evaluate_pooled(pairs: Sequence[tuple[str | Path | Sequence[Path], str | Path]]) -> dict:
    """``evaluate`` over several (shards, truth table) pairs as one set (e.g. samples of several seeds).

    Samples are independent: with more than one pair, each matched element's truth element is told
    apart by the pair's position, so the calibration cells count the elements of every sample.
    """
    matched: list[Matched] = []
    n_truth = unmatched = unlifted = 0
    for k, (shards, truth_path) in enumerate(pairs):
        m, n, u, ul = _match(shards, truth_path)
        if len(pairs) > 1:
            m = [replace(x, element=None if x.element is None else f"{k}/{x.element}") for x in m]
        matched += m
        n_truth, unmatched, unlifted = n_truth + n, unmatched + u, unlifted + ul
    return report_of(matched, n_truth, unmatched, unlifted)


def _row(name: str, s: dict, width: int = 22) -> str:
    if not s.get("n"):
        return f"{name:<{width}}{0:>6}"
    return (
        f"{name:<{width}}{s['n']:>6}{s['median_error_m']:>11.3f}{s['p90_error_m']:>9.3f}"
        f"{100 * s['share_over_0.5m']:>9.1f}%{100 * s['share_over_2m']:>7.1f}%"
        f"{100 * s['median_rel_depth_error']:>10.1f}%{100 * s['p90_rel_depth_error']:>10.1f}%"
        + (f"{100 * s['within_bound_90']:>10.1f}%{s['median_bound_90_m']:>10.2f}" if "within_bound_90" in s else "")
    )


def format_report(report: dict) -> str:
    head = f"matched {report['matched']} of {report['truth_elements']} truth elements ({report['unmatched_predictions']} predictions unmatched"
    head += f", {report['unlifted']} boxes unlifted)" if report.get("unlifted") else ")"
    lines = [
        head,
        f"{'group':<30}{'n':>6}{'median m':>11}{'p90 m':>9}{'>0.5 m':>10}{'>2 m':>8}{'med rel z':>11}{'p90 rel z':>11}"
        + (f"{'in 90% bd':>11}{'med bd m':>10}" if "within_bound_90" in report["overall"] else ""),
    ]
    lines.append(_row("all", report["overall"], 30))
    for group in ("by_depth_source", "by_kind", "by_range", "by_truth_lidar_support", "by_background_points"):
        for k, s in report.get(group, {}).items():
            lines.append(_row(f"{group[3:]}={k}", s, 30))
    if report.get("bound_calibration"):
        lines += format_bound_calibration(
            report["bound_calibration"],
            "errors within the 90% bound per depth source and range bin of the label (calibrated: ~90% each; n):",
        )
    if report.get("bound_calibration_by_reference"):
        lines += format_bound_calibration(
            report["bound_calibration_by_reference"],
            "LiDAR labels within the 90% bound by z = log(depth / reference) / the reference's sigma (n):",
        )
    return "\n".join(lines)


# -- comparisons ---------------------------------------------------------------------------------


def run_label(run_dir: Path) -> tuple[str, str]:
    """(fusion method, depth backend) of a run, from its first shard's metadata."""
    files = shard_files(run_dir)
    if not files:
        raise OutputError(f"no shards in {run_dir}")
    meta = read_shard_metadata(files[0])
    try:
        cfg = json.loads(meta.get("config", "{}"))  # the run's hashed configuration
    except ValueError:
        cfg = {}
    return cfg.get("fusion", {}).get("method", "?"), cfg.get("depth", {}).get("backend", "?")


def compare(runs: Mapping[str, str | Path], truth_path: str | Path) -> dict:
    """One report per labelled run, plus the matched elements for plotting (not in the JSON)."""
    result: dict = {"truth": str(truth_path), "runs": {}}
    for label, path in runs.items():
        matched, n_truth, unmatched, unlifted = _match(path, truth_path)
        method, backend = run_label(Path(path))
        result["runs"][label] = {
            "path": str(path),
            "fusion": method,
            "depth_backend": backend,
            "report": report_of(matched, n_truth, unmatched, unlifted),
            "_matched": matched,
        }
    return result


def labelled_runs(run_dirs: Sequence[str | Path]) -> dict[str, Path]:
    """Label each run by its fusion method (and the folder name when two share one)."""
    labels = [run_label(Path(p))[0] for p in run_dirs]
    out = {}
    for p, lab in zip(run_dirs, labels):
        name = lab if labels.count(lab) == 1 else f"{lab} ({Path(p).name})"
        out[name] = Path(p)
    return out


def comparison_json(result: dict) -> dict:
    return {
        "truth": result["truth"],
        "runs": {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")} for k, v in result["runs"].items()},
    }


def format_comparison(result: dict) -> str:
    bins = [range_bin_name(lo, hi) for lo, hi in RANGE_BINS_M]
    width = max([len("method")] + [len(k) for k in result["runs"]]) + 2
    head = (
        f"{'method':<{width}}{'n':>5}{'lidar':>7}{'median m':>10}{'p90 m':>8}{'>0.5 m':>8}{'>2 m':>7}{'med rel z':>11}"
        + "".join(f"{'med ' + b:>13}" for b in bins)
    )
    has_bg = any("by_background_points" in r["report"] for r in result["runs"].values())
    if has_bg:
        head += f"{'med bg-pts':>12}"
    lines = [f"3D center error against {result['truth']} (median error per range bin in m)", head]
    for label, r in result["runs"].items():
        rep = r["report"]
        s = rep["overall"]
        lidar = rep["by_depth_source"].get("lidar", {}).get("n", 0)
        if not s.get("n"):
            lines.append(f"{label:<{width}}{0:>5}")
            continue
        line = (
            f"{label:<{width}}{s['n']:>5}{lidar:>7}{s['median_error_m']:>10.3f}{s['p90_error_m']:>8.3f}"
            f"{100 * s['share_over_0.5m']:>7.1f}%{100 * s['share_over_2m']:>6.1f}%{100 * s['median_rel_depth_error']:>10.1f}%"
        )
        for b in bins:
            bs = rep["by_range"][b]
            line += f"{bs['median_error_m']:>13.3f}" if bs.get("n") else f"{'-':>13}"
        if has_bg:
            bg = rep.get("by_background_points", {}).get("with", {})
            line += f"{bg['median_error_m']:>12.3f}" if bg.get("n") else f"{'-':>12}"
        lines.append(line)
    sup = [
        (label, r["report"]["by_truth_lidar_support"]["supported"])
        for label, r in result["runs"].items()
        if r["report"].get("by_truth_lidar_support", {}).get("supported", {}).get("n")
    ]
    if sup:
        lines.append(
            "LiDAR-supported elements (the truth's element has returns in the sweep): median / p90 / share > 0.5 m / > 2 m"
        )
        for label, s in sup:
            lines.append(
                f"  {label:<{width}}{s['n']:>5}{s['median_error_m']:>10.3f}{s['p90_error_m']:>8.3f}"
                f"{100 * s['share_over_0.5m']:>7.1f}%{100 * s['share_over_2m']:>6.1f}%"
            )
    for label, r in result["runs"].items():
        rep = r["report"]
        if rep["matched"] != rep["truth_elements"] or rep.get("unlifted"):
            lines.append(
                f"{label}: matched {rep['matched']} of {rep['truth_elements']} truth elements, {rep.get('unlifted', 0)} unlifted"
            )
    return "\n".join(lines)


def plot_error_vs_range(result: dict, path: str | Path) -> Path:
    """PNG: per method, the elements' 3D error against range (points) and the median per range bin (line)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise ConfigError(f"the error-vs-range plot needs matplotlib (pip install matplotlib): {exc}") from None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 5), dpi=100)
    floor = 1e-3
    edges = [lo for lo, _ in RANGE_BINS_M]
    for i, (label, r) in enumerate(result["runs"].items()):
        matched = r.get("_matched") or []
        color = f"C{i % 10}"
        if not matched:
            continue
        rng = np.array([m.range_m for m in matched])
        err = np.maximum(np.array([m.error_m for m in matched]), floor)
        ax.scatter(rng, err, s=10, alpha=0.35, color=color)
        centers, medians = [], []
        for lo, hi in RANGE_BINS_M:
            sel = (rng >= lo) & (rng < hi)
            if sel.any():
                centers.append(float(np.median(rng[sel])))
                medians.append(float(np.median(err[sel])))
        ax.plot(centers, medians, "-o", color=color, label=f"{label} (median per bin)")
    for e in edges[1:]:
        ax.axvline(e, color="0.85", lw=0.8, zorder=0)
    ax.set_yscale("log")
    ax.set_xlabel("range of the true center from the ego (m)")
    ax.set_ylabel(f"3D center error (m, floored at {floor:g})")
    ax.set_title("Lifted TE center error against range")
    ax.legend(fontsize=8)
    ax.grid(True, which="major", axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)
    return path
