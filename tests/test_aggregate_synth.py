"""Aggregation on the synthetic log: far errors, two close lights, light states, fallbacks, calibration, resume."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pyarrow.parquet as pq
import pytest
from aggregate_synth import default_elements, synth_log

from te_label.consumers.evaluation.aggregate import evaluate_aggregate
from te_label.foundation.errors import OutputError
from te_label.io.shards.reader import read_shard_metadata
from te_label.runs.aggregate import AGGREGATE_SCHEMA, aggregate_run
from te_label.runs.aggregate.records import AGGREGATE_SCHEMA_VERSION


def _quiet(_msg):
    pass


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    log = synth_log(tmp_path_factory.mktemp("synth"), seed=0)
    summary = aggregate_run(log.run_dir, log=_quiet)
    return log, summary


def _rows(run_dir):
    out = []
    for f in sorted((run_dir / "aggregate").glob("*.parquet")):
        out.extend(pq.read_table(f).to_pylist())
    return out


def _joined(log):
    truth = {(t["frame_token"], t["te_id"]): t for t in pq.read_table(log.truth_path).to_pylist()}
    return [(row, te, truth[(row["frame_token"], te["te_id"])]) for row in _rows(log.run_dir) for te in row["tes"]]


def test_far_elements_are_placed_far_better_and_near_ones_no_worse(synth):
    log, summary = synth
    assert summary["files_written"] == 3 and summary["files"] == 3
    report = evaluate_aggregate(log.run_dir, log.truth_path)
    far = report["by_range"]["60m+"]
    assert far["n"] >= 20
    assert far["aggregated_median_m"] * 5 <= far["single_median_m"], far
    # short range (within the synthetic LiDAR's 35 m): all observations, and the LiDAR-supported ones among them
    joined = _joined(log)
    near = [(te, t) for _, te, t in joined if np.linalg.norm(t["center_ego_m"]) < 35.0]
    near_lidar = [(te, t) for te, t in near if t["depth_source"] == "lidar"]
    assert len(near) >= 15 and len(near_lidar) >= 8

    def med(pairs, key):
        return float(np.median([np.linalg.norm(np.subtract(te[key], t["center_ego_m"])) for te, t in pairs]))

    assert med(near, "agg_center_ego_m") <= med(near, "center_ego_m")
    assert med(near_lidar, "agg_center_ego_m") <= med(near_lidar, "center_ego_m") + 0.01
    assert report["by_method"]["triangulated"]["aggregated_median_m"] < 0.5  # the elements LiDAR never hits


def test_aggregated_centers_agree_across_frames(synth):
    log, _ = synth
    by_track = {}
    for row, te, _t in _joined(log):
        if te["track_id"] is not None and row["fallback"] is None:
            by_track.setdefault(te["track_id"], []).append(te)
    for tid, tes in by_track.items():
        world = np.array([te["agg_center_world_m"] for te in tes])
        assert np.ptp(world, axis=0).max() < 1e-9, tid  # one position per track
    # the camera, ego and LiDAR versions are the same point
    row, te, t = next((r, te, t) for r, te, t in _joined(log) if te["method"] == "lidar-fused")
    assert te["agg_center_cam_m"] is not None and te["agg_center_lidar_m"] is not None
    assert (
        abs(
            np.linalg.norm(te["agg_center_cam_m"])
            - np.linalg.norm(np.subtract(te["agg_center_ego_m"], [1.70079, 0.01595, 1.51096]))
        )
        < 1e-6
    )


def test_tracks_follow_the_elements_and_the_two_arm_lights_stay_apart(synth):
    log, summary = synth
    report = evaluate_aggregate(log.run_dir, log.truth_path)
    assert report["identity"]["agreement"] >= 0.98, report["identity"]
    tracks_of = {}
    for row, te, t in _joined(log):
        if te["track_id"] is not None:
            tracks_of.setdefault((row["scene_token"], t["element_id"]), set()).add(te["track_id"])
    arm = [e for e in default_elements() if e.position_road_m[0] == 110.0]
    assert len(arm) == 2 and abs(arm[0].position_road_m[1] - arm[1].position_road_m[1]) == 1.5
    scene = next(k[0] for k in tracks_of if k[1] == 0)
    a, b = tracks_of[(scene, arm[0].element_id)], tracks_of[(scene, arm[1].element_id)]
    assert len(a) == 1 and len(b) == 1 and a != b
    # the annotation ids of the synthetic log are per-frame indices: the report says they are not stable
    assert summary["annotation_id_agreement"]["same_id_given_same_track"] < 0.95


def test_light_states_switch_once_and_flickers_are_corrected(synth):
    log, summary = synth
    elements = {e.element_id: e for e in default_elements()}
    seq = {}
    for row, te, t in _joined(log):
        if row["fallback"] is None and te["kind"] == "traffic_light":
            seq.setdefault(t["element_id"], []).append(
                (t["frame_index"], te["raw_state"], te["smoothed_state"], t["true_class_id"])
            )
    names = {0: "unknown", 1: "red", 2: "green", 3: "yellow"}
    for eid, items in seq.items():
        items.sort()
        assert [s for _, _, s, _ in items] == [names[c] for _, _, _, c in items], (eid, items)
    switching = seq[2]
    assert {r for _, r, _, _ in switching} == {"red", "green"}
    assert [s for _, _, s, _ in switching] == sorted([s for _, _, s, _ in switching], key=lambda s: s != "red")  # red, then green
    flickers = [(eid, f) for eid, e in elements.items() if e.flicker for f in [e.flicker[0]]]
    for eid, frame in flickers:
        raw = {fi: r for fi, r, _, _ in seq[eid]}
        assert raw[frame] != names[elements[eid].class_id]  # the flicker is in the raw states
    assert summary["lights_changed_by_smoothing"] == len(flickers)


def test_frames_without_a_pose_and_a_one_frame_scene_fall_back_with_a_flag(synth):
    log, summary = synth
    rows = _rows(log.run_dir)
    no_pose = [r for r in rows if r["fallback"] == "no_pose"]
    one = [r for r in rows if r["fallback"] == "one_frame_scene"]
    assert len(no_pose) == 1 and len(one) == 1 and no_pose[0]["num_tes"] >= 2 and one[0]["num_tes"] == 2
    for r in no_pose + one:
        for te in r["tes"]:
            assert te["method"] == "single-frame" and te["fallback"] == r["fallback"]
            assert te["agg_center_ego_m"] == te["center_ego_m"] and te["agg_center_cam_m"] == te["center_cam_m"]
    assert all(te["track_id"] is None and te["agg_center_world_m"] is None for te in no_pose[0]["tes"])
    assert summary["frame_fallback"] == {"no_pose": 1, "one_frame_scene": 1}
    frames = pq.read_table(log.shard_paths[0]).num_rows + sum(pq.read_table(p).num_rows for p in log.shard_paths[1:])
    assert len(rows) == frames  # one row per frame, every frame
    assert summary["calibration"] == {"adapter": sum(1 for r in rows if r["fallback"] is None and r["num_tes"])}


def test_output_files_mirror_the_frames_shards(synth):
    log, summary = synth
    for shard in log.shard_paths:
        out = log.run_dir / "aggregate" / shard.name
        assert pq.read_schema(out).remove_metadata() == AGGREGATE_SCHEMA
        assert (
            pq.read_table(out, columns=["frame_token"]).column(0).to_pylist()
            == pq.read_table(shard, columns=["frame_token"]).column(0).to_pylist()
        )
        meta, src = read_shard_metadata(out), read_shard_metadata(shard)
        assert meta["config_hash"] == src["config_hash"] and meta["shard_id"] == src["shard_id"]
        assert meta["schema_version"] == AGGREGATE_SCHEMA_VERSION and meta["aggregate_hash"] == summary["aggregate_hash"]
        assert json.loads(meta["aggregate"])["gate_chi2"] > 0
    assert json.loads((log.run_dir / "aggregate.json").read_text())["tracks"] == summary["tracks"]
    # the main scene straddles the three files and keeps its track ids across them
    tids = [
        {
            te["track_id"]
            for r in pq.read_table(log.run_dir / "aggregate" / p.name).to_pylist()
            for te in r["tes"]
            if r["scene"] == "scene-0001" and te["track_id"] is not None
        }
        for p in log.shard_paths
    ]
    assert tids[0] & tids[1] and tids[1] & tids[2]


def test_without_the_dataroot_the_calibration_is_fitted_from_the_shards(synth, tmp_path):
    log, _ = synth
    run = tmp_path / "run"
    shutil.copytree(log.run_dir / "shards", run / "shards")
    cfg = json.loads((log.run_dir / "config.json").read_text())
    cfg["config"]["dataroot"] = str(tmp_path / "gone")
    (run / "config.json").write_text(json.dumps(cfg))
    notes = []
    summary = aggregate_run(run, log=notes.append)
    assert any("cannot be opened" in n for n in notes)
    assert set(summary["calibration"]) == {"shard-fit"}
    a, b = _rows(log.run_dir), _rows(run)
    for ra, rb in zip(a, b):
        for ta, tb in zip(ra["tes"], rb["tes"]):
            assert ta["track_id"] == tb["track_id"] and ta["method"] == tb["method"]
            assert np.allclose(ta["agg_center_ego_m"], tb["agg_center_ego_m"], atol=1e-6)
            if ta["agg_center_lidar_m"] is not None and tb["agg_center_lidar_m"] is None:
                assert rb["num_tes"] < 3  # the LiDAR frame is fitted only where three elements allow it


def test_resume_rewrites_only_missing_files_and_defers_behind_a_gap(synth, tmp_path):
    log, _ = synth
    run = tmp_path / "run"
    shutil.copytree(log.run_dir, run)
    middle = run / "aggregate" / log.shard_paths[1].name
    before = {p.name: p.stat().st_mtime_ns for p in (run / "aggregate").glob("*.parquet")}
    reference = pq.read_table(middle)
    middle.unlink()
    summary = aggregate_run(run, log=_quiet)
    assert summary["files_written"] == 1 and summary["files_skipped"] == 2
    assert pq.read_table(middle).equals(reference)  # the straddling scene was recomputed from all its files
    after = {p.name: p.stat().st_mtime_ns for p in (run / "aggregate").glob("*.parquet")}
    assert all(after[n] == before[n] for n in before if n != middle.name)
    again = aggregate_run(run, log=_quiet)
    assert again["files_written"] == 0 and again["files_skipped"] == 3
    assert aggregate_run(run, force=True, log=_quiet)["files_written"] == 3
    # a frames shard not written yet (e.g. another --shard slice): the files of its scenes wait
    shutil.move(run / "shards" / log.shard_paths[2].name, tmp_path / "later.parquet")
    for p in (run / "aggregate").glob("*.parquet"):
        p.unlink()
    notes = []
    partial = aggregate_run(run, log=notes.append)
    assert partial["files_written"] == 0 and len(partial["files_deferred"]) == 2, partial
    assert any("not written yet" in n for n in notes)
    shutil.move(tmp_path / "later.parquet", run / "shards" / log.shard_paths[2].name)
    done = aggregate_run(run, log=_quiet)
    assert done["files_written"] == 3 and not done["files_deferred"]
    assert pq.read_table(middle).equals(reference)


def test_an_output_of_a_removed_shard_is_removed_and_no_shards_is_an_error(synth, tmp_path):
    log, _ = synth
    run = tmp_path / "run"
    shutil.copytree(log.run_dir, run)
    (run / "aggregate" / "nuscenes-00009-deadbeef00.parquet").write_bytes(b"stale")
    assert aggregate_run(run, log=_quiet)["files_removed"] == 1
    with pytest.raises(OutputError, match="no frames shards"):
        aggregate_run(tmp_path / "empty", log=_quiet)


def test_without_lidar_every_track_is_triangulated_and_far_errors_still_drop(tmp_path):
    elements = [replace(e, lidar=False) for e in default_elements()]
    log = synth_log(tmp_path, seed=3, elements=elements, no_pose_frame=None, one_frame_scene=False)
    summary = aggregate_run(log.run_dir, log=_quiet)
    assert set(summary["track_methods"]) == {"triangulated"}
    far = evaluate_aggregate(log.run_dir, log.truth_path)["by_range"]["60m+"]
    assert far["aggregated_median_m"] * 5 <= far["single_median_m"], far
    for row in _rows(log.run_dir):
        for te in row["tes"]:
            assert te["baseline_m"] > 1.0 and te["parallax_deg"] > 1.0 and te["residual_m"] is not None
