"""`te-label stats` on the sample equals counts computed independently from the sample's own files."""

import json
import re
from collections import Counter

import pyarrow.parquet as pq
import pytest
from conftest import need, run_cli
from consume_common import labelled_sample20

from te_label.consumers.stats import compute_stats, format_stats
from te_label.foundation.records import TE_CLASSES


@pytest.fixture(scope="module")
def run_dir(sample20, tmp_path_factory):
    return labelled_sample20(sample20, tmp_path_factory)


def test_stats_equal_independent_counts(run_dir, sample20, tmp_path):
    tables = sample20 / "nuscenes" / "v1.0-mini"
    samples = json.loads((tables / "sample.json").read_text())
    scenes = json.loads((tables / "scene.json").read_text())
    annotated_ts = {p.stem for p in (sample20 / "openlanev2").rglob("info/*.json")}  # one JSON per annotated frame
    cam_ts = {}  # sample token -> CAM_FRONT timestamp (the OpenLane-V2 file name)
    calib = {c["token"]: c["sensor_token"] for c in json.loads((tables / "calibrated_sensor.json").read_text())}
    channel = {s["token"]: s["channel"] for s in json.loads((tables / "sensor.json").read_text())}
    for sd in json.loads((tables / "sample_data.json").read_text()):
        if sd["is_key_frame"] and channel[calib[sd["calibrated_sensor_token"]]] == "CAM_FRONT":
            cam_ts[sd["sample_token"]] = str(sd["timestamp"])
    labelled = {s["token"] for s in samples if cam_ts[s["token"]] in annotated_ts}
    scene_of = {s["token"]: s["scene_token"] for s in samples}
    truth = [t for t in pq.read_table(sample20 / "truth.parquet").to_pylist() if t["in_openlanev2"]]
    with_te = {t["frame_token"] for t in truth}
    per_class = Counter(TE_CLASSES[t["class_id"]].name for t in truth)
    # the depth-source mix from the shards, with duckdb
    need("duckdb", extra="readers")
    import duckdb

    files = sorted(str(p) for p in (run_dir / "shards").glob("*.parquet"))
    mix = dict(
        duckdb.connect()
        .execute(f"SELECT te.depth_source, count(*) FROM (SELECT unnest(tes) AS te FROM read_parquet({files!r})) GROUP BY 1")
        .fetchall()
    )

    proc = run_cli("stats", run_dir, "--json", "--json-out", tmp_path / "s.json", check=True)
    got = json.loads(proc.stdout)
    assert got == json.loads((tmp_path / "s.json").read_text())
    assert got["frames"] == len(samples) == 20 and got["scenes"] == len(scenes) == 2
    assert got["frames_labelled"] == len(labelled) and got["status"] == {"no_annotation": 20 - len(labelled), "ok": len(labelled)}
    assert got["frames_with_te"] == len(with_te) and 0 < len(with_te) < len(labelled)
    assert got["share_frames_with_te"] == pytest.approx(len(with_te) / len(labelled), abs=1e-6)
    assert got["share_all_frames_with_te"] == pytest.approx(len(with_te) / 20, abs=1e-6)
    assert got["scenes_with_te"] == len({scene_of[t] for t in with_te})
    assert got["scenes_labelled"] == len({scene_of[t] for t in labelled})
    assert got["tes"] == len(truth) and got["tes_per_class"] == {c.name: per_class.get(c.name, 0) for c in TE_CLASSES}
    assert got["depth_sources"] == mix and set(mix) == {"lidar", "mono"}
    assert got["depth_source_shares"]["lidar"] == pytest.approx(mix["lidar"] / len(truth), abs=1e-6)
    assert got["num_errors"] == 0 and got["errors"] == []

    table = run_cli("stats", run_dir, check=True).stdout
    assert f"frames with >=1 TE  {len(with_te)} = {100 * len(with_te) / len(labelled):.1f}% of {len(labelled)} labelled" in table
    assert re.search(rf"^lidar +{mix['lidar']} +{100 * mix['lidar'] / len(truth):.1f}%$", table, re.M) and "errors: 0" in table


def test_stats_counts_errors(sample6_copy, tmp_path):
    victim = sorted((sample6_copy / "nuscenes" / "samples" / "CAM_FRONT").glob("*.jpg"))[0]
    victim.write_bytes(b"not a jpeg")
    out = tmp_path / "run"
    run_cli(
        "run",
        "--dataroot",
        sample6_copy / "nuscenes",
        "--openlanev2",
        sample6_copy / "openlanev2",
        "--out",
        out,
        "--no-progress",
        check=True,
    )
    s = compute_stats(out)
    got = s.as_dict()
    assert got["num_errors"] == 1 and got["status"]["error"] == 1
    assert victim.name in got["errors"][0] and "cannot be decoded" in got["errors"][0]
    assert got["frames"] == 6 and got["frames_labelled"] == got["status"].get("ok", 0)
    assert f"errors: 1\n  {got['errors'][0]}" in format_stats(s)


def test_stats_of_a_folder_without_shards_is_an_error(tmp_path):
    proc = run_cli("stats", tmp_path)
    assert proc.returncode == 6 and "no shards" in proc.stderr
