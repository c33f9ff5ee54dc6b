"""Lifting any detector's output from a plain boxes file (JSON lines or Parquet)."""

import json

import pyarrow as pa
import pyarrow.parquet as pq
from conftest import run_cli

from te_label.foundation.records.classes import TE_CLASSES
from te_label.io.shards.reader import read_table


def _truth_rows(sample):
    return pq.read_table(sample / "truth.parquet").to_pylist()


def _box_row(t, **extra):
    """A boxes-file row of the truth's box ``t`` (its frame, box and class)."""
    box = {k: t[f"{k}_px"] for k in ("x_min", "y_min", "x_max", "y_max")}
    return {"frame_token": t["frame_token"], **box, "class_id": t["class_id"], **extra}


def test_boxes_jsonl_equals_openlanev2_source(sample6, tmp_path):
    truth = [t for t in _truth_rows(sample6) if t["in_openlanev2"]]
    lines = [json.dumps(_box_row(t, camera="CAM_FRONT", score=0.5, te_id=t["te_id"])) for t in truth]
    olv2 = tmp_path / "olv2"
    run_cli(
        "run",
        "--dataroot",
        sample6 / "nuscenes",
        "--openlanev2",
        sample6 / "openlanev2",
        "--out",
        olv2,
        "--no-progress",
        check=True,
    )
    ok_frames = [r["frame_token"] for r in read_table(olv2).to_pylist() if r["status"] == "ok"]
    # annotated frames with no TE are declared with a null box
    for token in ok_frames:
        if token not in {t["frame_token"] for t in truth}:
            lines.append(json.dumps({"frame_token": token, "x_min": None, "y_min": None, "x_max": None, "y_max": None}))
    boxes = tmp_path / "boxes.jsonl"
    boxes.write_text("\n".join(lines) + "\n")
    out = tmp_path / "run"
    run_cli("lift", "--dataroot", sample6 / "nuscenes", "--boxes", boxes, "--out", out, "--no-progress", check=True)
    a = {r["frame_token"]: r for r in read_table(out).to_pylist()}
    b = {r["frame_token"]: r for r in read_table(olv2).to_pylist()}
    assert a.keys() == b.keys()
    for token in a:
        assert a[token]["status"] == b[token]["status"]
        ca = sorted((te["te_id"], te["center_ego_m"], te["depth_source"]) for te in a[token]["tes"])
        cb = sorted((te["te_id"], te["center_ego_m"], te["depth_source"]) for te in b[token]["tes"])
        assert ca == cb
        assert all(te["score"] == 0.5 for te in a[token]["tes"])


def test_boxes_parquet_with_class_names_and_errors(sample6, tmp_path):
    truth = [t for t in _truth_rows(sample6) if t["in_openlanev2"]]
    names = [c.name for c in TE_CLASSES]  # by class id
    rows = [
        {
            "frame_token": t["frame_token"],
            "camera": "CAM_FRONT",
            "x_min": float(t["x_min_px"]),
            "y_min": float(t["y_min_px"]),
            "x_max": float(t["x_max_px"]),
            "y_max": float(t["y_max_px"]),
            "class_name": names[t["class_id"]],
        }
        for t in truth
    ]
    bad_token = truth[0]["frame_token"]
    rows.append(
        {
            "frame_token": bad_token,
            "camera": "CAM_FRONT",
            "x_min": 1.0,
            "y_min": 1.0,
            "x_max": 5.0,
            "y_max": 9.0,
            "class_name": "purple",
        }
    )
    path = tmp_path / "b.parquet"
    pq.write_table(pa.Table.from_pylist(rows), path)
    out = tmp_path / "run"
    run_cli("lift", "--dataroot", sample6 / "nuscenes", "--boxes", path, "--out", out, "--no-progress", check=True)
    got = {r["frame_token"]: r for r in read_table(out).to_pylist()}
    assert got[bad_token]["status"] == "error"
    assert "unknown traffic-element class name 'purple'" in got[bad_token]["error"] and str(path) in got[bad_token]["error"]
    assert f"row {len(rows)}" in got[bad_token]["error"]
    good = [t for t in truth if t["frame_token"] != bad_token]
    lifted = sum(r["num_tes"] for r in got.values())
    assert lifted == len(good) and good
    frames_without_rows = set(got) - {r["frame_token"] for r in rows}
    assert all(got[t]["status"] == "no_annotation" for t in frames_without_rows)


def test_unknown_boxes_format_is_a_config_error(sample6, tmp_path):
    p = tmp_path / "b.csv"
    p.write_text("frame_token\n")
    proc = run_cli("lift", "--dataroot", sample6 / "nuscenes", "--boxes", p, "--out", tmp_path / "o")
    assert proc.returncode == 2 and "unknown format '.csv'" in proc.stderr


def test_jsonl_rows_are_read_one_object_per_line(tmp_path):
    """The one-parse fast path returns what a line-by-line parse does, and refuses what it refuses, by line."""
    import pytest

    from te_label.foundation.errors import DatasetError
    from te_label.stages.detect.boxes_file import read_rows

    rows = [{"frame_token": f"f{i}", "x_min": 1.5 * i, "class_id": i % 13, "te_id": None} for i in range(50)]
    good = tmp_path / "good.jsonl"
    good.write_text("\n".join(json.dumps(r) for r in rows[:25]) + "\n\n  \n" + "\n".join(json.dumps(r) for r in rows[25:]) + "\n")
    assert read_rows(good) == rows
    lines = [json.dumps(r) for r in rows[:4]]
    bad_files = {
        3: [*lines[:2], lines[2] + ", " + lines[3]],  # two objects on one line: a valid list when joined, not JSON lines
        2: [lines[0], '{"frame_token": "a", "x": [1', "2]}"],  # one object split over two lines
        4: [*lines[:3], "[1, 2]"],  # a line that is JSON but not an object: read as given (rows are checked later)
    }
    for line_no, content in bad_files.items():
        path = tmp_path / f"bad{line_no}.jsonl"
        path.write_text("\n".join(content) + "\n")
        if line_no == 4:
            assert read_rows(path)[-1] == [1, 2]
            continue
        with pytest.raises(DatasetError, match=f"line {line_no}: not JSON"):
            read_rows(path)


def test_nan_is_a_missing_value_in_both_readers(sample6, tmp_path):
    """NaN (what pandas writes for an empty number cell, and Python's json for float('nan')) reads as missing:
    a NaN box is a frame seen without TEs, a NaN error is no error, a NaN kind is no kind; in the lift's
    boxes source and in eval-detect's reader alike."""
    from te_label.consumers.evaluation.detect import read_boxes_file

    nan = float("nan")
    truth = [t for t in _truth_rows(sample6) if t["in_openlanev2"]]
    frames = sorted({t["frame_token"] for t in _truth_rows(sample6)})
    rows = [_box_row(t, score=0.5, error=nan, kind=nan if i % 2 else None) for i, t in enumerate(truth)]
    empty = [f for f in frames if f not in {t["frame_token"] for t in truth}] or frames[:1]
    rows += [{"frame_token": f, "x_min": nan, "y_min": nan, "x_max": nan, "y_max": nan, "error": nan} for f in empty]
    boxes = tmp_path / "boxes.jsonl"
    boxes.write_text("\n".join(json.dumps(r) for r in rows) + "\n")  # json writes NaN as NaN
    assert "NaN" in boxes.read_text()
    read = read_boxes_file(boxes)
    assert len(read.boxes) == len(truth) and not read.errors and set(empty) <= {img[0] for img in read.images}
    out = tmp_path / "run"
    run_cli("lift", "--dataroot", sample6 / "nuscenes", "--boxes", boxes, "--out", out, "--no-progress", check=True)
    labelled = read_table(out).to_pylist()
    assert all(r["status"] == "ok" for r in labelled)
    assert sum(len(r["tes"]) for r in labelled) == len(truth)


def test_a_detectors_box_centre_error_widens_the_bounds_not_the_labels(sample6, tmp_path):
    truth = [t for t in _truth_rows(sample6) if t["in_openlanev2"]]
    boxes = tmp_path / "boxes.jsonl"
    boxes.write_text("\n".join(json.dumps(_box_row(t, score=0.9)) for t in truth) + "\n")
    runs = {}
    for rel in ("0", "0.05"):
        out = tmp_path / f"run{rel}"
        args = ("--dataroot", sample6 / "nuscenes", "--boxes", boxes, "--out", out, "--no-progress")
        run_cli("lift", *args, "--box-center-sigma-rel", rel, check=True)
        runs[rel] = {(r["frame_token"], te["te_id"]): te for r in read_table(out).to_pylist() for te in r["tes"]}
    a, b = runs["0"], runs["0.05"]
    assert a.keys() == b.keys() and a
    assert all(a[k]["center_ego_m"] == b[k]["center_ego_m"] for k in a)  # the same labels
    wider = [b[k]["error_bound_90_m"] > a[k]["error_bound_90_m"] for k in a if a[k]["error_bound_90_m"] is not None]
    assert wider and all(wider)
    # the aggregation takes the run's value as the bias one element's boxes share over its frames: on the same
    # frames, the same positions as without it and wider bounds for the tracks of several views
    import shutil

    from te_label.runs.aggregate.config import AggregateConfig
    from te_label.runs.aggregate.run import aggregate_run

    run = tmp_path / "run0.05"
    without = tmp_path / "without"
    shutil.copytree(run, without)
    run_cli("aggregate", run, "--force", check=True)
    aggregate_run(without, force=True, log=lambda _: None, config=AggregateConfig(box_bias_sigma_rel=0.0))

    def elements(out):
        tables = sorted((out / "aggregate").glob("*.parquet"))
        return {(r["frame_token"], te["te_id"]): te for p in tables for r in pq.read_table(p).to_pylist() for te in r["tes"]}

    a, b = elements(without), elements(run)
    assert a.keys() == b.keys() and all(a[k]["agg_center_ego_m"] == b[k]["agg_center_ego_m"] for k in a)
    tracks = [k for k in a if a[k]["method"] == "lidar-fused"]
    assert tracks and all(b[k]["error_bound_90_m"] > a[k]["error_bound_90_m"] for k in tracks)
