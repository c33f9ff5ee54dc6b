"""Tests of the built-in synthetic sample (te_label.sample)."""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from te_label.foundation.geometry import SE3
from te_label.foundation.records.classes import NUM_CLASSES, te_class
from te_label.sample import (
    NUSCENES_VERSION,
    TRUTH_SCHEMA,
    SampleExistsError,
    SampleOptionError,
    SampleSummary,
    generate_sample,
    load_truth,
)
from te_label.sample.realism import BOX_CLIP_PX

TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "log")
EMPTY = ("attribute", "category", "instance", "map", "sample_annotation", "visibility")
HEX32 = re.compile(r"^[0-9a-f]{32}$")


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> SampleSummary:
    return generate_sample(tmp_path_factory.mktemp("sample") / "out", frames=20, seed=0)


@pytest.fixture(scope="module")
def tables(sample) -> dict[str, list[dict]]:
    d = sample.nuscenes_root / sample.nuscenes_version
    return {p.stem: json.loads(p.read_text()) for p in d.glob("*.json")}


@pytest.fixture(scope="module")
def truth(sample) -> list[dict]:
    return load_truth(sample.truth_path).to_pylist()


@pytest.fixture(scope="module")
def index(tables):
    return _index(tables)


def _index(tables):
    """Per sample token: (camera sample_data, lidar sample_data); plus token -> row maps."""
    sd = {}
    for r in tables["sample_data"]:
        sd.setdefault(r["sample_token"], {})[r["fileformat"]] = r
    poses = {r["token"]: r for r in tables["ego_pose"]}
    calib = {r["token"]: r for r in tables["calibrated_sensor"]}
    return sd, poses, calib


def _se3(row: dict) -> SE3:
    return SE3.from_quat_wxyz(row["rotation"], row["translation"])


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_determinism_and_seed(sample, tmp_path):
    again = generate_sample(tmp_path / "again", frames=20, seed=0)
    a, b = _files(sample.out_dir), _files(again.out_dir)
    assert a.keys() == b.keys()
    for name in a:
        if name.endswith(".jpg"):
            pa_ = np.asarray(Image.open(sample.out_dir / name))
            pb_ = np.asarray(Image.open(again.out_dir / name))
            assert np.array_equal(pa_, pb_), name
        else:
            assert a[name] == b[name], name
    other = generate_sample(tmp_path / "other", frames=8, seed=1)
    o = _files(other.out_dir)
    assert o["nuscenes/v1.0-mini/scene.json"] != a["nuscenes/v1.0-mini/scene.json"]
    lidar_a = sorted(v for k, v in a.items() if k.endswith(".pcd.bin"))[0]
    lidar_o = sorted(v for k, v in o.items() if k.endswith(".pcd.bin"))[0]
    assert lidar_a != lidar_o
    assert o["truth.parquet"] != a["truth.parquet"]


def test_refuses_to_overwrite_and_validates(sample, tmp_path):
    with pytest.raises(SampleExistsError):
        generate_sample(sample.out_dir, frames=1)
    with pytest.raises(SampleOptionError):
        generate_sample(tmp_path / "bad", frames=0)
    assert issubclass(SampleExistsError, FileExistsError) and issubclass(SampleOptionError, ValueError)
    small = generate_sample(tmp_path / "small", frames=2, seed=5)
    again = generate_sample(tmp_path / "small", frames=1, seed=5, overwrite=True)
    assert again.frames == 1 and len(list((tmp_path / "small" / "nuscenes" / "samples" / "LIDAR_TOP").iterdir())) == 1
    assert small.frames == 2 and small.scenes == 1


def test_summary_and_truth_schema(sample, truth):
    assert sample.num_frames == 20 and sample.num_scenes == 2
    assert (sample.frames, sample.scenes, sample.tes) == (20, 2, len(truth))
    assert sample.num_tes == len(truth) > 0
    assert sample.num_tes_with_lidar == sum(r["num_lidar_hits"] > 0 for r in truth)
    assert load_truth(sample.truth_path).schema.equals(TRUTH_SCHEMA)


def test_nuscenes_tables(sample, tables):
    for name in TABLES:
        assert tables[name], name
    for name in EMPTY:
        assert tables[name] == [], name
    assert {(r["channel"], r["modality"]) for r in tables["sensor"]} == {("CAM_FRONT", "camera"), ("LIDAR_TOP", "lidar")}
    for name in TABLES:
        for r in tables[name]:
            assert HEX32.match(r["token"]), (name, r["token"])
    samples = {r["token"]: r for r in tables["sample"]}
    assert len(samples) == 20
    for sc in tables["scene"]:
        assert re.match(r"^scene-\d{4}$", sc["name"])
        chain, tok = [], sc["first_sample_token"]
        while tok:
            chain.append(tok)
            assert samples[tok]["scene_token"] == sc["token"]
            nxt = samples[tok]["next"]
            if nxt:
                assert samples[nxt]["prev"] == tok
            tok = nxt
        assert chain[-1] == sc["last_sample_token"] and len(chain) == sc["nbr_samples"]
        assert samples[chain[0]]["prev"] == ""
    sds = tables["sample_data"]
    assert len(sds) == 40 and all(r["is_key_frame"] and r["prev"] == "" and r["next"] == "" for r in sds)
    poses = {r["token"]: r for r in tables["ego_pose"]}
    assert len(poses) == 40
    for r in sds:
        assert poses[r["ego_pose_token"]]["timestamp"] == r["timestamp"]
        f = sample.nuscenes_root / r["filename"]
        assert f.is_file()
        if r["fileformat"] == "jpg":
            assert re.match(r"^samples/CAM_FRONT/n015-.*__CAM_FRONT__\d{16}\.jpg$", r["filename"])
            assert (r["width"], r["height"]) == (1600, 900)
            with Image.open(f) as im:
                assert im.size == (1600, 900) and im.format == "JPEG"
        else:
            assert re.match(r"^samples/LIDAR_TOP/n015-.*__LIDAR_TOP__\d{16}\.pcd\.bin$", r["filename"])
            assert (r["width"], r["height"], r["fileformat"]) == (0, 0, "pcd")


def test_timing_and_distinct_poses(tables, index):
    """Camera and LiDAR poses are the ego's at their own timestamps: they differ by the scene's speed
    times the 20-45 ms between them. The realistic sample's ego stands still in some scenes (the two
    poses then coincide) and drives at 2-16 m/s in the others (``te_label.sample.realism``)."""
    sd, poses, _ = index
    speeds = []
    for scene in tables["scene"]:
        samples = [s for s in tables["sample"] if s["scene_token"] == scene["token"]]
        samples.sort(key=lambda s: s["timestamp"])
        lidar = [poses[sd[s["token"]]["pcd"]["ego_pose_token"]] for s in samples]
        # the scene's speed from its keyframes (constant speed along the road; the lateral sway moves
        # the ego by at most 0.2 m/s x 0.5 s between keyframes)
        steps = [
            np.linalg.norm(np.subtract(b["translation"], a["translation"])) / ((b["timestamp"] - a["timestamp"]) * 1e-6)
            for a, b in zip(lidar, lidar[1:])
        ]
        speed = float(np.median(steps))
        assert speed == 0.0 or 2.0 - 0.4 <= speed <= 16.0 + 0.4, speed
        speeds.append(speed)
        for s in samples:
            cam, lid = sd[s["token"]]["jpg"], sd[s["token"]]["pcd"]
            assert s["timestamp"] == lid["timestamp"]
            dt_s = (lid["timestamp"] - cam["timestamp"]) * 1e-6
            assert 0.020 <= dt_s <= 0.045
            pc, pl = poses[cam["ego_pose_token"]], poses[lid["ego_pose_token"]]
            moved = np.linalg.norm(np.subtract(pl["translation"], pc["translation"]))
            assert abs(moved - speed * dt_s) <= 0.02, (moved, speed, dt_s)
            if speed > 0:
                assert moved > 0.02  # distinct poses: at least 2 m/s over 20 ms, less the tolerance
    assert max(speeds) > 0, "no scene of the sample drives: the camera/LiDAR pose difference is not exercised"


def test_lidar_files(sample, tables):
    for r in tables["sample_data"]:
        if r["fileformat"] != "pcd":
            continue
        raw = (sample.nuscenes_root / r["filename"]).read_bytes()
        assert len(raw) % 20 == 0
        pts = np.frombuffer(raw, dtype="<f4").reshape(-1, 5)
        assert 20_000 <= len(pts) <= 40_000
        assert np.all(np.isfinite(pts))
        assert set(np.unique(pts[:, 4]).astype(int)) <= set(range(32))
        rng_m = np.linalg.norm(pts[:, :3], axis=1)
        assert rng_m.max() <= 100.2 and rng_m.min() > 1.0


@pytest.mark.parametrize("realism", ["realistic", "easy"])
def test_center_projects_into_box(realism, truth, index, sample20_easy):
    """The box center is the element's projected center, to the box's rounding and perspective
    (1.5 px: easy boxes grow by one margin on every side), plus, on the realistic sample, half the
    span of its per-edge jitter (``BOX_CLIP_PX``: edges move independently, -2..+3 px)."""
    if realism == "easy":
        tables = {p.stem: json.loads(p.read_text()) for p in (sample20_easy / "nuscenes" / NUSCENES_VERSION).glob("*.json")}
        index, truth = _index(tables), load_truth(sample20_easy / "truth.parquet").to_pylist()
        tolerance_px = 1.5
    else:
        tolerance_px = 1.5 + (BOX_CLIP_PX[1] - BOX_CLIP_PX[0]) / 2
    sd, _, calib = index
    assert truth
    for r in truth:
        cam = sd[r["frame_token"]]["jpg"]
        K = np.array(calib[cam["calibrated_sensor_token"]]["camera_intrinsic"])
        p = np.array(r["center_cam_m"])
        assert p[2] > 0
        uv = (K @ p)[:2] / p[2]
        center = np.array([(r["x_min_px"] + r["x_max_px"]) / 2, (r["y_min_px"] + r["y_max_px"]) / 2])
        assert np.abs(uv - center).max() <= tolerance_px, r
        assert 0 <= r["x_min_px"] < r["x_max_px"] <= 1599 and 0 <= r["y_min_px"] < r["y_max_px"] <= 899
        assert r["y_max_px"] - r["y_min_px"] >= 6


def test_frames_consistent_with_tables(truth, index):
    sd, poses, calib = index
    for r in truth:
        cam, lid = sd[r["frame_token"]]["jpg"], sd[r["frame_token"]]["pcd"]
        world_SE3_ego_cam = _se3(poses[cam["ego_pose_token"]])
        world_SE3_ego_lidar = _se3(poses[lid["ego_pose_token"]])
        ego_SE3_cam = _se3(calib[cam["calibrated_sensor_token"]])
        ego_SE3_lidar = _se3(calib[lid["calibrated_sensor_token"]])
        c_world = np.array(r["center_world_m"])
        c_ego = world_SE3_ego_cam.inverse().transform_points(c_world)
        np.testing.assert_allclose(r["center_ego_m"], c_ego, atol=1e-6)
        np.testing.assert_allclose(r["center_cam_m"], ego_SE3_cam.inverse().transform_points(c_ego), atol=1e-6)
        lidar_SE3_world = world_SE3_ego_lidar.compose(ego_SE3_lidar).inverse()
        np.testing.assert_allclose(r["center_lidar_m"], lidar_SE3_world.transform_points(c_world), atol=1e-6)
        assert r["depth_m"] == pytest.approx(r["center_cam_m"][2])
        assert r["range_m"] == pytest.approx(float(np.linalg.norm(r["center_ego_m"])))
        assert r["camera"] == "CAM_FRONT"


def test_lidar_support_and_background(sample, truth, index):
    hits = np.array([r["num_lidar_hits"] for r in truth])
    assert (hits > 0).any() and (hits == 0).any()
    assert any(r["has_background_points"] for r in truth)
    # A supported TE has LiDAR returns near its box at its depth (lidar -> ego -> world -> ego -> cam).
    sd, poses, calib = index
    cache: dict[str, np.ndarray] = {}
    checked = found = 0
    for r in truth:
        if r["num_lidar_hits"] == 0:
            continue
        cam, lid = sd[r["frame_token"]]["jpg"], sd[r["frame_token"]]["pcd"]
        if r["frame_token"] not in cache:
            pts = np.fromfile(sample.nuscenes_root / lid["filename"], dtype="<f4").reshape(-1, 5)[:, :3].astype(np.float64)
            cam_SE3_lidar = (
                _se3(calib[cam["calibrated_sensor_token"]])
                .inverse()
                .compose(_se3(poses[cam["ego_pose_token"]]).inverse())
                .compose(_se3(poses[lid["ego_pose_token"]]))
                .compose(_se3(calib[lid["calibrated_sensor_token"]]))
            )
            cache[r["frame_token"]] = cam_SE3_lidar.transform_points(pts)
        pc = cache[r["frame_token"]]
        K = np.array(calib[cam["calibrated_sensor_token"]]["camera_intrinsic"])
        m = pc[:, 2] > 1.0
        uv = (pc[m] @ K.T)[:, :2] / pc[m, 2:3]
        e = 3
        near = (
            (uv[:, 0] >= r["x_min_px"] - e)
            & (uv[:, 0] <= r["x_max_px"] + e)
            & (uv[:, 1] >= r["y_min_px"] - e)
            & (uv[:, 1] <= r["y_max_px"] + e)
            & (np.abs(pc[m, 2] - r["depth_m"]) < 0.6)
        )
        checked += 1
        found += bool(near.any())
    assert checked > 0 and found >= 0.95 * checked


def test_all_classes_and_stable_element_ids(truth):
    assert {r["class_id"] for r in truth} == set(range(NUM_CLASSES))
    by_element = {}
    for r in truth:
        by_element.setdefault(r["element_id"], set()).add((r["class_id"], r["scene_token"]))
    assert all(len(v) == 1 for v in by_element.values())
    per_frame = Counter((r["frame_token"], r["te_id"]) for r in truth)
    assert max(per_frame.values()) == 1


def test_openlanev2_matches_truth(sample, tables, truth, index):
    sd, poses, _ = index
    scenes = {r["token"]: r for r in tables["scene"]}
    seg_of = {}
    for i, sc in enumerate(tables["scene"]):
        seg_of[sc["token"]] = f"{i:05d}"
    rows_by_frame: dict[str, list[dict]] = {}
    for r in truth:
        rows_by_frame.setdefault(r["frame_token"], []).append(r)
    missing, empty, with_json = [], [], []
    for s in tables["sample"]:
        cam = sd[s["token"]]["jpg"]
        seg = seg_of[s["scene_token"]]
        info = sample.openlanev2_root / "train" / seg / "info" / f"{cam['timestamp']}.json"
        rows = sorted(rows_by_frame.get(s["token"], []), key=lambda r: int(r["te_id"]))
        if not info.exists():
            missing.append(s)
            assert all(not r["in_openlanev2"] for r in rows)
            continue
        with_json.append(s)
        assert all(r["in_openlanev2"] for r in rows)
        d = json.loads(info.read_text())
        assert list(d) == ["version", "segment_id", "meta_data", "timestamp", "sensor", "pose", "annotation"]
        assert d["segment_id"] == seg and d["timestamp"] == cam["timestamp"]
        assert d["meta_data"] == {"source": "nuscenes", "source_id": s["scene_token"]}
        assert s["scene_token"] in scenes
        cs = d["sensor"]["CAM_FRONT"]
        assert cs["image_path"] == f"train/{seg}/image/CAM_FRONT/{cam['timestamp']}.jpg"
        assert (sample.openlanev2_root / cs["image_path"]).read_bytes() == (sample.nuscenes_root / cam["filename"]).read_bytes()
        assert cs["intrinsic"]["distortion"] == [0.0, 0.0, 0.0]
        pose = _se3(poses[cam["ego_pose_token"]])
        np.testing.assert_allclose(d["pose"]["rotation"], pose.rotation, atol=1e-9)
        np.testing.assert_allclose(d["pose"]["translation"], pose.translation, atol=1e-9)
        ann = d["annotation"]
        assert list(ann) == ["lane_centerline", "traffic_element", "topology_lclc", "topology_lcte"]
        tes = ann["traffic_element"]
        assert [t["id"] for t in tes] == [r["te_id"] for r in rows] == [str(i) for i in range(len(rows))]
        for t, r in zip(tes, rows):
            assert t["attribute"] == r["class_id"] and t["category"] == te_class(r["class_id"]).category
            assert t["points"] == [[r["x_min_px"], r["y_min_px"]], [r["x_max_px"], r["y_max_px"]]]
        if not tes:
            empty.append(s)
    assert missing and empty
    assert len(missing) == sample.num_frames_without_annotation and len(empty) == sample.num_frames_without_tes
    assert any(rows_by_frame.get(s["token"]) for s in missing)  # a frame with TEs but no annotation
    for sc in tables["scene"]:
        assert any(s["scene_token"] == sc["token"] for s in with_json)


def _ego_lane_index(lanes: list[dict]) -> int:
    from te_label.stages.topo.graph import Lane, find_ego_lane

    found = find_ego_lane([Lane(str(l["id"]), np.array(l["points"])) for l in lanes])
    return [str(l["id"]) for l in lanes].index(found[0])


def test_openlanev2_lanes_and_topology_are_consistent(sample, tables):
    """Centerlines (ego frame), LCLC and LCTE of the generated OpenLane-V2 files agree with the world."""
    infos = [json.loads(p.read_text()) for p in sorted(sample.openlanev2_root.glob("train/*/info/*.json"))]
    assert infos
    two_successors = turns = governed = 0
    lane_ids_per_segment: dict[str, dict] = {}
    for d in infos:
        ann = d["annotation"]
        lanes, tes = ann["lane_centerline"], ann["traffic_element"]
        m, n = len(lanes), len(tes)
        assert m >= 2, "every frame sees its road's lanes"
        lclc, lcte = np.array(ann["topology_lclc"]), np.array(ann["topology_lcte"]).reshape(m, n)
        assert lclc.shape == (m, m) and set(np.unique(lclc)) <= {0, 1} and set(np.unique(lcte)) <= {0, 1}
        assert np.all(np.diag(lclc) == 0)
        for lane in lanes:
            pts = np.array(lane["points"])
            assert pts.shape == (11, 3) and isinstance(lane["id"], int) and isinstance(lane["is_intersection_or_connector"], bool)
            # on the ground (ego pitch/roll of a few mrad tilt it in the ego frame)
            assert np.all(np.abs(pts[:, 2]) < 0.05 + 0.008 * np.linalg.norm(pts[:, :2], axis=1))
            # ids are stable within a segment: the same id always names the same road-frame polyline length
            length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
            prev = lane_ids_per_segment.setdefault(d["segment_id"], {}).setdefault(lane["id"], length)
            assert abs(prev - length) < 1e-2
        for i, j in zip(*np.nonzero(lclc)):  # row = predecessor: its end is the successor's start
            assert np.linalg.norm(np.array(lanes[i]["points"][-1]) - np.array(lanes[j]["points"][0])) < 1e-3
        assert np.all(lcte.sum(axis=0) <= 1)  # a TE governs at most one lane
        for i, k in zip(*np.nonzero(lcte)):
            lane, _te = lanes[i], tes[k]
            assert not lane["is_intersection_or_connector"]
            governed += 1
        succ = lclc.sum(axis=1)
        two_successors += int(np.any(succ >= 2))
        for i in np.nonzero(succ >= 2)[0]:
            ends = [np.array(lanes[j]["points"]) for j in np.nonzero(lclc[i])[0]]
            headings = [np.degrees(np.arctan2(*(e[-1, :2] - e[-2, :2])[::-1])) for e in ends]
            turns += int(max(headings) - min(headings) > 60)
        from te_label.stages.topo.graph import point_polyline_distance

        ego = _ego_lane_index(lanes)
        assert point_polyline_distance(np.zeros(2), np.array(lanes[ego]["points"])[:, :2])[0] < 0.5  # the ego drives on y = 0
    assert governed > 0
    assert two_successors > 0 and turns > 0, "some frames approach an intersection (a lane with several successors, turns)"


def test_governing_tes_stand_ahead_of_their_lanes_end(sample, truth, tables):
    """LCTE links a TE to the lane whose end (a stop position) lies at most 50 m before it, or 2 m after it
    (ego frame, truth centres)."""
    centers = {(r["frame_token"], r["te_id"]): np.array(r["center_ego_m"]) for r in truth}
    frame_of_ts = {r["timestamp"]: r["sample_token"] for r in tables["sample_data"] if r["fileformat"] == "jpg"}
    checked = 0
    for p in sorted(sample.openlanev2_root.glob("train/*/info/*.json")):
        d = json.loads(p.read_text())
        frame = frame_of_ts[d["timestamp"]]
        ann = d["annotation"]
        lcte = np.array(ann["topology_lcte"]).reshape(len(ann["lane_centerline"]), len(ann["traffic_element"]))
        for i, k in zip(*np.nonzero(lcte)):
            end = np.array(ann["lane_centerline"][i]["points"][-1])
            ahead = centers[(frame, ann["traffic_element"][k]["id"])][0] - end[0]
            assert -2.5 <= ahead <= 55.0, (p.name, ahead)
            checked += 1
    assert checked > 0
