"""The NAVSIM / OpenScene adapter on a fixture in the real layout (see navsim_fixture.py)."""

import json
import os
import pickle
import re
import shutil
from pathlib import Path

import navsim_fixture as nf
import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import need, run_cli

from te_label.foundation.errors import DatasetError, FrameError
from te_label.io.datasets import open_adapter
from te_label.io.datasets.navsim import NAVSIM_CAMERAS, NavsimAdapter, load_frame_pickle
from te_label.io.shards.reader import read_table

REPO = Path(__file__).resolve().parents[1]
LOG_A, LOG_B = list(nf.LOGS)


@pytest.fixture(scope="module", autouse=True)
def index_cache(tmp_path_factory):
    """The NAVSIM index cache of these tests (and of the CLI runs they start) in a folder of their own."""
    folder = tmp_path_factory.mktemp("te-label-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TE_LABEL_CACHE_DIR", str(folder))
        yield folder / "navsim-index"


@pytest.fixture(scope="module")
def fixture(tmp_path_factory, index_cache):
    need("pypcd4", extra="pointcloud")  # the logs' LiDAR is .pcd
    return nf.write_navsim_fixture(tmp_path_factory.mktemp("navsim") / "openscene")


@pytest.fixture
def fixture_copy(fixture, tmp_path):
    dst = tmp_path / "openscene"
    shutil.copytree(fixture.root, dst)
    return dst


def _pickle_frames(root, log):
    with (root / "navsim_logs" / nf.SPLIT / f"{log}.pkl").open("rb") as fh:
        return pickle.load(fh)


def _navsim_run(fixture, boxes, out, stages, *extra, **kwargs):
    """``te-label run --pipeline pipelines/navsim.yaml`` over the fixture with a boxes file, into ``out``."""
    args = ("--dataroot", fixture.root, "--boxes", boxes, "--stages", stages, *extra, "--out", out, "--no-progress")
    return run_cli("run", "--pipeline", REPO / "pipelines" / "navsim.yaml", *args, **kwargs)


def test_frame_keys_order_and_metadata(fixture):
    a = open_adapter("navsim", str(fixture.root))
    assert a.split == "mini" and a.cameras == ("CAM_F0",)
    keys = a.frame_keys()
    assert [k.frame_token for k in keys] == [f.token for f in fixture.frames]  # by log, then time
    assert [k.log for k in keys] == [LOG_A] * 3 + [LOG_B] * 2
    raw = _pickle_frames(fixture.root, LOG_A)[1]
    k = keys[1]
    assert (k.dataset, k.timestamp_us, k.scene, k.scene_token) == (
        "navsim",
        raw["timestamp"],
        raw["scene_name"],
        raw["scene_token"],
    )
    frame = a.load_frame(k)
    assert frame.metadata["traffic_lights"] == raw["traffic_lights"] == fixture.traffic_lights[k.frame_token]
    assert frame.metadata["log_name"] == LOG_A and frame.metadata["map_location"] == "us-nv-las-vegas-strip"
    view = frame.camera("CAM_F0")
    # data_path / lidar_path are relative to sensor_blobs/<split>/; their file names are not frame tokens
    assert (
        view.image_relpath == f"sensor_blobs/mini/{raw['cams']['CAM_F0']['data_path']}"
        and k.frame_token not in view.image_relpath
    )
    assert view.image_path == fixture.root / view.image_relpath and view.timestamp_us == k.timestamp_us
    assert frame.lidar.relpath == f"sensor_blobs/mini/{raw['lidar_path']}" and raw["lidar_path"].startswith(
        f"{LOG_A}/MergedPointCloud/"
    )


def _navsim_formula_px(cam_dict, points_ego):
    """NAVSIM's projection of the ego-frame merged cloud (navsim/visualization/camera.py:288-299), written
    from its definition: p_cam = R^-1 (p - t) with R, t = sensor2lidar_*, then K; pinhole."""
    r = np.asarray(cam_dict["sensor2lidar_rotation"], dtype=np.float64)
    t = np.asarray(cam_dict["sensor2lidar_translation"], dtype=np.float64)
    p_cam = (np.linalg.inv(r) @ (np.asarray(points_ego, dtype=np.float64) - t).T).T
    p_img = (np.asarray(cam_dict["cam_intrinsic"], dtype=np.float64) @ p_cam.T).T
    return p_img[:, :2] / p_img[:, 2:3], p_cam


def test_golden_projection_and_frames(fixture):
    a = NavsimAdapter(fixture.root)
    frame = a.load_frame(a.frame_keys()[0])
    cam = frame.camera("CAM_F0").camera
    assert (cam.width_px, cam.height_px, cam.fx_px, cam.cx_px, cam.cy_px) == (1920, 1080, 1500.0, 960.0, 540.0)
    # sensor2lidar is camera -> ego, used unchanged: the camera sits at ego (1.5, 0, 1.5) whatever lidar2ego says
    np.testing.assert_allclose(cam.ego_SE3_cam.translation, [1.5, 0.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(cam.ego_SE3_cam.rotation, nf.R_EGO_CAM_FORWARD, atol=1e-12)
    np.testing.assert_allclose(cam.distortion, nf.DISTORTION, atol=0)
    assert frame.lidar.ego_SE3_lidar.allclose(frame.lidar.ego_SE3_lidar.identity())  # merged cloud: ego frame
    assert frame.lidar.world_SE3_ego.allclose(frame.camera("CAM_F0").world_SE3_ego)  # one pose per frame
    raw = _pickle_frames(fixture.root, LOG_A)[0]
    np.testing.assert_allclose(frame.lidar.world_SE3_ego.matrix, raw["ego2global"], atol=1e-9)
    # golden: NAVSIM's own formula on the pickle's values puts the ego point (21.5, 2, 3.5) at the pinhole pixel
    # (810, 390), z 20 m; te-label's camera gives that pixel distorted by the pickle's coefficients (OpenCV's model)
    pts_ego = np.array([[21.5, 2.0, 3.5], [31.5, -3.0, 2.5]])
    navsim_px, navsim_cam = _navsim_formula_px(raw["cams"]["CAM_F0"], pts_ego)
    np.testing.assert_allclose(navsim_px, [nf.LIGHT_PINHOLE_PX, nf.SIGN_PINHOLE_PX], atol=1e-9)
    uv, z = cam.project_cam(frame.cam_SE3_lidar("CAM_F0").transform_points(pts_ego))
    np.testing.assert_allclose(z, [20.0, 30.0], atol=1e-12)
    np.testing.assert_allclose(uv, nf.distorted_px(navsim_cam, raw["cams"]["CAM_F0"]["distortion"]), atol=1e-9)
    np.testing.assert_allclose(uv, [nf.LIGHT_PX, nf.SIGN_PX], atol=1e-9)
    assert np.linalg.norm(uv[0] - navsim_px[0]) > 1.0  # the distortion moves it
    # a box center lifted at its known depth returns the point (< 1 cm: to the micrometre)
    p_ego = cam.ego_SE3_cam.transform_points(cam.backproject(uv, z))
    np.testing.assert_allclose(p_ego, pts_ego, atol=1e-6)
    points = frame.lidar.load()
    assert points.shape[1] == 6 and points.dtype == np.float64
    uv, z = cam.project_cam(frame.cam_SE3_lidar("CAM_F0").transform_points(points[:, :3]))
    x0, y0, x1, y1 = nf.LIGHT_BOX
    in_box = (uv[:, 0] >= x0) & (uv[:, 0] <= x1) & (uv[:, 1] >= y0) & (uv[:, 1] <= y1) & (z > 1)
    face = in_box & (np.abs(z - 20.0) < 1e-5)  # the housing's face; the rest is the wall behind it
    assert face.sum() >= 30 and np.all(z[in_box & ~face] > 60)


def test_golden_projection_without_distortion(tmp_path):
    fx = nf.write_navsim_fixture(tmp_path / "pinhole", distortion=None)
    a = NavsimAdapter(fx.root, logs=[LOG_B])
    frame = a.load_frame(a.frame_keys()[0])
    cam = frame.camera("CAM_F0").camera
    assert cam.distortion is None  # zero coefficients: the pinhole
    raw = _pickle_frames(fx.root, LOG_B)[0]
    pts_ego = np.array([[21.5, 2.0, 3.5], [31.5, -3.0, 2.5], [60.0, -20.0, 0.0]])
    navsim_px, _ = _navsim_formula_px(raw["cams"]["CAM_F0"], pts_ego)
    uv, _ = cam.project_cam(frame.cam_SE3_lidar("CAM_F0").transform_points(pts_ego))
    np.testing.assert_allclose(uv, navsim_px, atol=1e-9)


def test_non_identity_lidar2ego_is_ignored_and_reported(fixture, tmp_path, capfd):
    raw = _pickle_frames(fixture.root, LOG_A)[0]
    assert np.abs(np.asarray(raw["lidar2ego_translation"])).max() > 1.0  # a roof LiDAR, as nuPlan's lidar table has it
    a = NavsimAdapter(fixture.root)
    assert len(a.lidar2ego_notes) == 2  # once per log, not per frame
    note = a.lidar2ego_notes[0]
    assert LOG_A in note and "[1.52, 0.0, 1.91]" in note and "ignored" in note
    flat = nf.write_navsim_fixture(tmp_path / "flat", identity_lidar2ego=True)
    b = NavsimAdapter(flat.root)
    assert b.lidar2ego_notes == []
    # the cameras (and so every label) are the same with and without the LiDAR offset
    fa, fb = a.load_frame(a.frame_keys()[0]), b.load_frame(b.frame_keys()[0])
    assert fa.camera("CAM_F0").camera.ego_SE3_cam.allclose(fb.camera("CAM_F0").camera.ego_SE3_cam)
    assert fa.cam_SE3_lidar("CAM_F0").allclose(fb.cam_SE3_lidar("CAM_F0"))
    # the warning reaches the user once per log (the run's parent process opens the adapter)
    out = tmp_path / "run"
    boxes = fixture.write_boxes(tmp_path / "boxes.jsonl")
    # the warning is once per log and process: a fresh process, as a user runs it
    proc = _navsim_run(fixture, boxes, out, "lift", "--no-aggregate", check=True, subprocess=True)
    warned = [line for line in proc.stderr.splitlines() if "lidar2ego is not the identity" in line]
    assert len(warned) == 2 and any(LOG_A in w for w in warned) and any(LOG_B in w for w in warned)


def test_all_eight_cameras_are_selectable(fixture):
    a = NavsimAdapter(fixture.root, cameras=NAVSIM_CAMERAS)
    frame = a.load_frame(a.frame_keys()[0])
    assert [v.name for v in frame.cameras] == list(NAVSIM_CAMERAS)
    poses = nf.camera_poses()
    for v in frame.cameras:
        np.testing.assert_allclose(v.camera.ego_SE3_cam.rotation, poses[v.name][0], atol=1e-12)
        np.testing.assert_allclose(v.camera.ego_SE3_cam.translation, poses[v.name][1], atol=1e-12)
        assert v.image_path.is_file()
    back = frame.camera("CAM_B0").camera  # a point 20 m behind the ego, at the camera's height, is on its optical axis
    t = poses["CAM_B0"][1]
    uv, z = back.project_cam(back.ego_SE3_cam.inverse().transform_points(np.array([t[0] - 20.0, t[1], t[2]])))
    np.testing.assert_allclose(uv[0], [960.0, 540.0], atol=1e-9)
    np.testing.assert_allclose(z, [20.0], atol=1e-12)
    with pytest.raises(DatasetError, match=r"NAVSIM has no camera\(s\) \['CAM_FRONT'\].*CAM_F0"):
        NavsimAdapter(fixture.root, cameras=("CAM_FRONT",))


def test_selection_by_logs_tokens_and_scenes(fixture_copy, tmp_path):
    root = fixture_copy
    tokens = [k.frame_token for k in NavsimAdapter(root).frame_keys()]
    (root / "navsim_logs" / "mini" / f"{LOG_A}.pkl").write_bytes(b"garbage")  # only read when asked for
    b = NavsimAdapter(root, logs=[LOG_B])
    assert [k.frame_token for k in b.frame_keys()] == tokens[3:]
    assert [k.frame_token for k in NavsimAdapter(root, scenes=[LOG_B]).frame_keys()] == tokens[3:]
    with pytest.raises(DatasetError, match=f"NAVSIM pickle .*{LOG_A}.pkl cannot be read"):
        NavsimAdapter(root)
    root2 = nf.write_navsim_fixture(tmp_path / "clean").root
    list_file = tmp_path / "tokens.txt"
    list_file.write_text(f"# navtest-like list\n{tokens[4]}\n\n{tokens[0]}  # a comment\n")
    assert [k.frame_token for k in NavsimAdapter(root2, tokens=list_file).frame_keys()] == [tokens[0], tokens[4]]
    mixed = NavsimAdapter(root2, scenes=[LOG_A, tokens[4]])
    assert [k.frame_token for k in mixed.frame_keys()] == tokens[:3] + [tokens[4]]
    assert [k.frame_token for k in NavsimAdapter(root2, logs=[LOG_A], tokens=[tokens[1], tokens[2]]).frame_keys()] == tokens[1:3]
    with pytest.raises(DatasetError, match=r"no log\(s\) \['nope'\]"):
        NavsimAdapter(root2, logs=["nope"])
    with pytest.raises(DatasetError, match="1 selected token"):
        NavsimAdapter(root2, logs=[LOG_B], tokens=[tokens[0]])
    with pytest.raises(DatasetError, match=r"no log, scene or frame \['ffffffffffffffff'\]"):
        NavsimAdapter(root2, scenes=["ffffffffffffffff"])


def test_splits_and_not_a_dataroot(fixture_copy, tmp_path):
    root = fixture_copy
    with pytest.raises(DatasetError, match="not a NAVSIM dataroot: .*navsim_logs does not exist"):
        NavsimAdapter(tmp_path)
    shutil.copytree(root / "navsim_logs" / "mini", root / "navsim_logs" / "test")
    with pytest.raises(DatasetError, match=r"several splits \['mini', 'test'\]; name one with --dataset-version"):
        NavsimAdapter(root)
    assert len(NavsimAdapter(root, version="mini").frame_keys()) == 5
    with pytest.raises(DatasetError, match=r"sensor_blobs/test does not exist"):
        NavsimAdapter(root, version="test")
    with pytest.raises(DatasetError, match="not a NAVSIM split"):
        NavsimAdapter(root, version="trainval")


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_pickles_outside_the_dataroot_or_with_foreign_globals_are_refused(fixture_copy, tmp_path):
    root = fixture_copy
    logs = root / "navsim_logs" / "mini"
    marker = tmp_path / "executed"
    outside = tmp_path / "outside.pkl"
    outside.write_bytes(pickle.dumps([_Evil(marker)]))
    (logs / "zz_link.pkl").symlink_to(outside)
    with pytest.raises(DatasetError, match="refusing to load NAVSIM pickle .*zz_link.pkl: it resolves to .*outside the dataroot"):
        NavsimAdapter(root)
    with pytest.raises(DatasetError, match="outside the dataroot"):
        load_frame_pickle(outside, root)
    (logs / "zz_link.pkl").unlink()
    shutil.copy(outside, logs / "zz_evil.pkl")  # inside the dataroot, but it names os.system
    with pytest.raises(DatasetError, match=r"zz_evil.pkl: refusing global '(posix|os)\.system'"):
        NavsimAdapter(root)
    assert not marker.exists(), "the pickle's payload ran"
    with pytest.raises(DatasetError, match="log names must be pickle stems"):
        NavsimAdapter(root, logs=["../../outside"])


def test_bad_sensor_files_are_frame_errors(fixture_copy):
    root = fixture_copy
    frames = _pickle_frames(root, LOG_B)
    frames[0]["cams"]["CAM_F0"]["data_path"] = "../../../etc/passwd"
    frames[1]["cams"]["CAM_F0"]["sensor2lidar_rotation"] = np.full((3, 3), np.nan)
    with (root / "navsim_logs" / "mini" / f"{LOG_B}.pkl").open("wb") as fh:
        pickle.dump(frames, fh)
    a = NavsimAdapter(root, logs=[LOG_B])
    k0, k1 = a.frame_keys()
    with pytest.raises(
        FrameError, match=f"frame {k0.frame_token}: CAM_F0 image path '../../../etc/passwd' leaves .*sensor_blobs/mini"
    ):
        a.load_frame(k0)
    with pytest.raises(FrameError, match=f"frame {k1.frame_token}: CAM_F0 calibration .*not finite.*{LOG_B}.pkl"):
        a.load_frame(k1)
    a = NavsimAdapter(root, logs=[LOG_A])
    k = a.frame_keys()[0]
    pcd = a.load_frame(k).lidar.path
    pcd.write_bytes(pcd.read_bytes()[:300])
    with pytest.raises(
        FrameError,
        match=f"frame {k.frame_token}: LiDAR (file cannot be read as PCD|.pcd holds fewer points than its header says).*{pcd.name}",
    ):
        a.load_frame(k).lidar.load()
    pcd.unlink()
    with pytest.raises(FrameError, match="LiDAR file is missing"):
        a.load_frame(k).lidar.load()


def test_end_to_end_with_a_boxes_file(fixture, tmp_path):
    boxes = fixture.write_boxes(tmp_path / "boxes.jsonl")
    out = tmp_path / "run"
    proc = _navsim_run(fixture, boxes, out, "lift,navsim-meta", check=True)
    assert re.search(r"^frames +5 ", proc.stdout, re.M)
    rows = {r["frame_token"]: r for r in read_table(out).to_pylist()}
    assert list(rows) == [f.token for f in fixture.frames]
    for f in fixture.frames:
        r = rows[f.token]
        if f.log == LOG_B and f.index == 1:
            assert r["status"] == "no_annotation" and r["num_tes"] == 0
            continue
        assert r["status"] == "ok" and r["error"] is None
        assert r["cameras"][0]["image_path"].startswith(f"sensor_blobs/mini/{f.log}/CAM_F0/")
        tes = {te["te_id"].split("-")[-1]: te for te in r["tes"]}
        assert set(tes) == ({"light"} if f.has_light else set()) | ({"sign"} if f.has_sign else set())
        if f.has_light:  # LiDAR on the housing's face at z = 20 m
            te = tes["light"]
            assert te["depth_source"] == "lidar" and te["class_name"] == "red" and te["camera"] == "CAM_F0"
            assert te["depth_m"] == pytest.approx(20.0, abs=1e-6) and te["num_support_points"] >= 30
            # the box is the bounding box of the distorted outline: its center is ~0.5 px off the projected center
            np.testing.assert_allclose(te["center_ego_m"], nf.LIGHT_EGO, atol=2e-3)
            np.testing.assert_allclose(te["center_cam_m"], [-2.0, -2.0, 20.0], atol=2e-3)
        if f.has_sign:  # no LiDAR: the size prior, 1500 * 0.75 / 37.5 = 30 m
            te = tes["sign"]
            assert te["depth_source"] == "mono" and te["class_name"] == "turn_left" and te["num_support_points"] == 0
            assert te["lidar_depth_m"] is None or te["lidar_depth_m"] > 60  # at most the wall far behind
            # the face rectangle solved from the distorted box (the box's pixel length would give 30.07 m)
            assert te["depth_m"] == pytest.approx(30.0, abs=0.01)
            np.testing.assert_allclose(te["center_ego_m"], nf.SIGN_EGO, atol=0.01)
    # the traffic_lights field, as the pickle has it
    meta = {r["frame_token"]: r for r in read_table(sorted((out / "navsim").glob("*.parquet"))).to_pylist()}
    assert list(meta) == list(rows)
    for token, r in meta.items():
        assert [(t["lane_connector_id"], t["is_red"]) for t in r["traffic_lights"]] == fixture.traffic_lights[token]
        assert r["driving_command"] == [0, 1, 0, 0] and r["map_location"] == "us-nv-las-vegas-strip"

    # the consumers read NAVSIM runs too: stats, and a picture (NAVSIM grid 128 x 256 cells at 4 px)
    from te_label.consumers.planner import bev_grid
    from te_label.consumers.render import CLASS_COLORS, FrameRenderer
    from te_label.consumers.stats import compute_stats

    st = compute_stats(out).as_dict()
    assert (st["frames"], st["scenes"], st["frames_labelled"], st["frames_with_te"], st["tes"]) == (5, 2, 4, 3, 6)
    assert st["depth_sources"] == {"lidar": 3, "mono": 3}
    assert bev_grid(out).shape == (13, 128, 256)
    res = FrameRenderer(out).render(fixture.frames[0].token, tmp_path / "f.png")
    assert (res.layout.width_px, res.layout.height_px) == (960 + 8 + 256 * 4, 26 + 540) and res.notes == ()
    from PIL import Image

    im = Image.open(res.path).convert("RGB")
    x, y = res.layout.image_px(nf.LIGHT_BOX[0], (nf.LIGHT_BOX[1] + nf.LIGHT_BOX[3]) / 2)
    assert im.getpixel((round(x), round(y))) == CLASS_COLORS[1]  # the red light's box
    px, py = res.layout.bev_px(bev_grid(out), *nf.LIGHT_EGO[:2])
    assert im.getpixel((int(px), int(py))) == CLASS_COLORS[1]  # its BEV dot

    # --log and --tokens select; with nuScenes they are refused
    toks = tmp_path / "t.txt"
    toks.write_text(f"{fixture.frames[0].token}\n{fixture.frames[4].token}\n")
    out2 = tmp_path / "run2"
    _navsim_run(fixture, boxes, out2, "lift", "--tokens", toks, check=True)
    assert read_table(out2).column("frame_token").to_pylist() == [fixture.frames[0].token, fixture.frames[4].token]
    out3 = tmp_path / "run3"
    _navsim_run(fixture, boxes, out3, "lift", "--log", LOG_B, check=True)
    assert set(read_table(out3).column("log").to_pylist()) == {LOG_B}
    out4 = tmp_path / "run4"  # --log and --tokens together AND: the listed frames, each of which must lie in the logs
    toks_b = tmp_path / "tb.txt"
    toks_b.write_text(f"{fixture.frames[4].token}\n{fixture.frames[3].token}\n")
    _navsim_run(fixture, boxes, out4, "lift", "--log", LOG_B, "--tokens", toks_b, check=True)
    assert read_table(out4).column("frame_token").to_pylist() == [fixture.frames[3].token, fixture.frames[4].token]
    config = json.loads((out4 / "config.json").read_text())["config"]
    assert config["logs"] == [LOG_B] and config["tokens"] == [fixture.frames[4].token, fixture.frames[3].token]
    assert config["scenes"] is None
    outside = _navsim_run(fixture, boxes, tmp_path / "run5", "lift", "--log", LOG_B, "--tokens", toks)
    assert outside.returncode == 3 and fixture.frames[0].token in outside.stderr  # listed, but not in LOG_B
    bad = run_cli("run", "--dataroot", fixture.root, "--boxes", boxes, "--log", LOG_B, "--out", tmp_path / "x")
    assert bad.returncode == 2 and "--log and --tokens select NAVSIM" in bad.stderr
    # without --camera or the pipeline file, the dataset's own front camera is used
    default_cam = run_cli(
        "run",
        "--dataset",
        "navsim",
        "--dataroot",
        fixture.root,
        "--boxes",
        boxes,
        "--out",
        tmp_path / "y",
        "--no-progress",
        check=True,
    )
    assert default_cam.returncode == 0
    assert {c["camera"] for r in read_table(tmp_path / "y").to_pylist() for c in r["cameras"]} == {"CAM_F0"}
    nocam = run_cli(
        "run",
        "--dataset",
        "navsim",
        "--dataroot",
        fixture.root,
        "--boxes",
        boxes,
        "--camera",
        "CAM_FRONT",
        "--out",
        tmp_path / "z",
    )
    assert nocam.returncode == 3 and "NAVSIM has no camera(s) ['CAM_FRONT']" in nocam.stderr


def test_navsim_schema_is_checked_in():
    from te_label.runs.schemas import component_schema_json

    path = REPO / "schemas" / "navsim.v1.json"
    assert json.loads(path.read_text()) == component_schema_json("navsim-meta")
    fields = {f["name"]: f for f in json.loads(path.read_text())["fields"]}
    assert [f["name"] for f in fields["traffic_lights"]["item"]["fields"]] == ["lane_connector_id", "is_red"]


def test_end_to_end_with_a_detector_built_from_a_yaml(fixture, tmp_path):
    """The plumbing with a YOLO built from a model yaml (random weights): every frame labelled, no error."""
    import yaml

    from te_label.stages.detect.yolo import te_model_yaml

    model = te_model_yaml("yolo26n.yaml", tmp_path)
    pipeline = yaml.safe_load((REPO / "pipelines" / "navsim.yaml").read_text())
    pipeline["detect"] = {"model": str(model), "imgsz": 64, "conf": 0.001, "max_det": 5}
    path = tmp_path / "navsim-detect.yaml"
    path.write_text(yaml.safe_dump(pipeline))
    out = tmp_path / "run"
    proc = run_cli(
        "run",
        "--pipeline",
        path,
        "--dataroot",
        fixture.root,
        "--stages",
        "detect,lift,navsim-meta",
        "--limit",
        "2",
        "--out",
        out,
        "--no-progress",
        check=True,
    )
    assert re.search(r"^frames +2 ", proc.stdout, re.M)
    rows = read_table(out).to_pylist()
    assert [r["status"] for r in rows] == ["ok", "ok"]
    for r in rows:
        assert r["num_tes"] <= 5 and all(te["camera"] == "CAM_F0" and te["te_id"].startswith("CAM_F0:") for te in r["tes"])
    assert len(pq.read_table(sorted((out / "navsim").glob("*.parquet"))[0])) == 2
    assert json.loads((out / "run.json").read_text())["totals"]["frames"] == 2


def test_missing_pcd_is_lifted_mono_only_and_flagged(fixture, fixture_copy, tmp_path):
    a = NavsimAdapter(fixture_copy)
    keys = a.frame_keys()
    victim = keys[0]
    a.load_frame(victim).lidar.path.unlink()
    boxes = fixture.write_boxes(tmp_path / "boxes.jsonl")
    out = tmp_path / "run"
    run_cli(*nf.run_argv(fixture_copy, boxes, out), check=True)
    rows = {r["frame_token"]: r for r in read_table(out).to_pylist()}
    r = rows[victim.frame_token]
    assert r["status"] == "ok" and r["lidar_status"] == "missing" and r["num_tes"] == 2
    assert {te["depth_source"] for te in r["tes"]} == {"mono"}  # the light had LiDAR on its face; now the size prior
    assert not any(x["lidar_status"] not in ("ok", None) for t, x in rows.items() if t != victim.frame_token)
    strict = tmp_path / "strict"
    run_cli(
        "run",
        "--pipeline",
        REPO / "pipelines" / "navsim.yaml",
        "--dataroot",
        fixture_copy,
        "--boxes",
        boxes,
        "--out",
        strict,
        "--no-progress",
        "--no-aggregate",
        "--require-lidar",
        check=True,
    )
    r = {x["frame_token"]: x for x in read_table(strict).to_pylist()}[victim.frame_token]
    assert r["status"] == "error" and "LiDAR file is missing" in r["error"] and victim.frame_token in r["error"]


def test_index_is_read_once_and_tokens_read_only_their_pickles(fixture_copy, index_cache):
    root = fixture_copy
    cold = NavsimAdapter(root)
    assert cold.index_pickles_read == 2 and len(list(index_cache.glob("*.json"))) >= 2
    warm = NavsimAdapter(root)  # the next run, or a spawned worker: the JSON index, no pickle
    assert warm.index_pickles_read == 0 and warm.frame_keys() == cold.frame_keys()
    assert warm.lidar2ego_notes == cold.lidar2ego_notes and len(warm.lidar2ego_notes) == 2  # the check survives the cache
    assert NavsimAdapter(root, index_cache=False).index_pickles_read == 2
    # --tokens of one log: labelling reads only that log's pickle, once, however many of its frames
    keys = cold.frame_keys()
    b_tokens = [k.frame_token for k in keys if k.log == LOG_B]
    sel = NavsimAdapter(root, tokens=b_tokens)
    assert sel.index_pickles_read == 0 and [k.frame_token for k in sel.frame_keys()] == b_tokens
    assert len(sel.lidar2ego_notes) == 1 and LOG_B in sel.lidar2ego_notes[0]  # only the logs selected
    frames = [sel.load_frame(k) for k in sel.frame_keys()]
    assert sel._frames.reads == 1 and all(f.camera("CAM_F0").image_path.is_file() for f in frames)
    # a pickle rewritten after the index was built: re-indexed on the next start; a stale index is a frame error
    pkl = root / "navsim_logs" / nf.SPLIT / f"{LOG_B}.pkl"
    dicts = _pickle_frames(root, LOG_B)[::-1]
    stale = NavsimAdapter(root, logs=[LOG_B])
    with pkl.open("wb") as fh:
        pickle.dump(dicts, fh)
    os.utime(pkl, ns=(1, 1))
    with pytest.raises(FrameError, match="the pickle changed since it was indexed"):
        stale.load_frame(stale.frame_keys()[0])
    fresh = NavsimAdapter(root, logs=[LOG_B])
    assert fresh.index_pickles_read == 1 and fresh.frame_keys() == stale.frame_keys()  # keys sorted by time
    assert fresh.load_frame(fresh.frame_keys()[0]).key == fresh.frame_keys()[0]
