"""eval-3d (and the aggregate evaluation) on labels whose te_ids are a detector's: matched by 2D box."""

import json

import pyarrow.parquet as pq
from conftest import run_cli


def test_detector_style_ids_are_matched_by_box(sample6, tmp_path):
    truth = pq.read_table(sample6 / "truth.parquet").to_pylist()
    rows = []
    for i, t in enumerate(truth):  # the truth boxes, 1 px off, under detector ids and in a shuffled order
        rows.append(
            {
                "frame_token": t["frame_token"],
                "camera": t["camera"],
                "x_min": t["x_min_px"] + 1,
                "y_min": t["y_min_px"],
                "x_max": t["x_max_px"] + 1,
                "y_max": t["y_max_px"],
                "class_id": t["class_id"],
                "score": 0.5 + 0.4 * ((i * 7) % 10) / 10,
                "te_id": f"CAM_FRONT:{(i * 5) % 97}",
            }
        )
    first = truth[0]
    rows.append(
        {
            "frame_token": first["frame_token"],
            "camera": "CAM_FRONT",
            "x_min": 2.0,
            "y_min": 2.0,
            "x_max": 12.0,
            "y_max": 12.0,
            "class_id": 1,
            "score": 0.99,
            "te_id": "CAM_FRONT:spurious",
        }
    )  # overlaps no truth box
    seen, unique = set(), []
    for r in rows:  # te_ids are unique per frame
        key = (r["frame_token"], r["te_id"])
        if key in seen:
            r["te_id"] += f"-{len(unique)}"
        seen.add((r["frame_token"], r["te_id"]))
        unique.append(r)
    boxes = tmp_path / "boxes.jsonl"
    boxes.write_text("".join(json.dumps(r) + "\n" for r in unique))
    run = tmp_path / "run"
    run_cli("lift", "--dataroot", sample6 / "nuscenes", "--boxes", boxes, "--out", run, "--no-progress", check=True)
    proc = run_cli("eval-3d", run, "--truth", sample6 / "truth.parquet", "--json", tmp_path / "e.json", check=True)
    report = json.loads((tmp_path / "e.json").read_text())
    assert report["truth_elements"] == len(truth)
    assert report["matched"] == len(truth) and report["unmatched_predictions"] == 1, proc.stdout
    assert report["by_depth_source"]["lidar"]["median_error_m"] < 0.1  # the lifted centers land on the truth's
    # the aggregation's evaluation joins the same way
    agg = run_cli("aggregate", run, "--truth", sample6 / "truth.parquet", "--json", check=True)
    evaluation = json.loads(agg.stdout)["evaluation"]
    assert evaluation["matched"] == len(truth) and evaluation["unmatched_aggregate_elements"] == 1
    assert evaluation["identity"]["agreement"] > 0.9
