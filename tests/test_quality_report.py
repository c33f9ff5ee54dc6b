"""scripts/quality_report.py as a user runs it: real te-label processes per step, pooled tables, resume (issue 12)."""

import json
import subprocess
import sys
from pathlib import Path

from conftest import need

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "quality_report.py"


def _report(work: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), str(work), "--seeds", "31,32", "--frames", "10", *extra],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=REPO,
    )


def test_two_seeds_are_labelled_with_every_rule_pooled_and_resumed(tmp_path):
    work = tmp_path / "q"
    proc = _report(work, "--json", str(tmp_path / "r.json"), "--markdown", str(tmp_path / "r.md"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["seeds"] == [31, 32] and set(r["rules"]) == {"robust", "reference", "lidar-median"}
    per_seed = []
    for seed in (31, 32):
        from te_label.consumers.evaluation.lift3d import evaluate

        per_seed.append(evaluate(work / f"s{seed}" / "run", work / f"s{seed}" / "sample" / "truth.parquet"))
        for rule in ("reference", "lidar-median"):  # the baselines' re-lifts, aggregated
            assert (work / f"s{seed}" / "run" / "fusion" / rule / "aggregate.json").exists()
    robust = r["rules"]["robust"]
    # pooled: the two samples' elements added up, never merged
    assert robust["single_frame"]["matched"] == sum(s["matched"] for s in per_seed) > 0
    cells = robust["single_frame"]["bound_calibration"]["lidar"]
    assert sum(c["n"] for c in cells.values()) == sum(c["n"] for s in per_seed for c in s["bound_calibration"]["lidar"].values())
    assert robust["aggregated"]["by_track"]["n"] > 0
    # every single-frame LiDAR label with a reference falls in one cell of the slice by agreement with it
    by_ref = robust["single_frame"]["bound_calibration_by_reference"]["lidar"]
    assert set(by_ref) == {"z<-1", "-1..1", "1..1.64", "z>1.64"}  # the JSON sorts its keys
    assert 0 < sum(c["n"] for c in by_ref.values()) <= sum(c["n"] for c in cells.values())
    # the printed tables: one row per rule with the LiDAR-supported figures, then the calibration with verdicts
    text = (tmp_path / "r.md").read_text()
    assert text == proc.stdout[: len(text)]
    for rule in ("`robust`", "`reference`", "`lidar-median`"):
        assert rule in text
    assert "Single-frame 90% bound" in text and "Aggregated 90% bound" in text
    assert "miscalibrated cells (robust):" in proc.stdout and "by agreement with the reference (robust" in proc.stdout
    assert "Single-frame LiDAR labels by z = log(depth / reference)" in text

    # a second call finds every step done: no te-label process runs again, the same figures come out
    logs = {s: (work / f"s{s}" / "log.txt").read_text() for s in (31, 32)}
    again = _report(work, "--json", str(tmp_path / "r2.json"))
    assert again.returncode == 0, again.stderr[-2000:]
    assert {s: (work / f"s{s}" / "log.txt").read_text() for s in (31, 32)} == logs
    assert json.loads((tmp_path / "r2.json").read_text()) == r


def test_a_failing_step_names_its_log(tmp_path):
    work = tmp_path / "q"
    (work / "s31").mkdir(parents=True)
    (work / "s31" / "sample").write_text("not a folder")  # te-label sample cannot write there
    proc = _report(work)
    assert proc.returncode != 0
    assert "te-label sample failed" in proc.stderr and str(work / "s31" / "log.txt") in proc.stderr


def test_detector_boxes_are_reported_beside_the_annotated_ones(tmp_path):
    need("ultralytics", "cv2", extra="models")  # the built-in detector
    work = tmp_path / "q"
    proc = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            str(work),
            "--seeds",
            "33",
            "--frames",
            "10",
            "--detector",
            "--json",
            str(tmp_path / "r.json"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads((tmp_path / "r.json").read_text())
    det = r["rules"]["robust, detector boxes"]
    assert det["single_frame"]["matched"] > 0 and det["single_frame"]["bound_calibration"]
    config = json.loads((work / "s33" / "run-detector" / "config.json").read_text())["config"]
    assert config["box_source"] == "detector" and config["fusion"]["box_center_sigma_rel"] == 0.03
    assert "`robust, detector boxes`: single-frame 90% bound" in proc.stdout
    assert "miscalibrated cells (robust, detector boxes):" in proc.stdout
