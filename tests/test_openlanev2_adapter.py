"""The OpenLane-V2 adapter on its own: subset_B (the sample) and subset_A layouts, mono-only lifting."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from te_label.foundation.errors import DatasetError, FrameError
from te_label.io.datasets import open_adapter
from te_label.io.datasets.nuscenes import NuScenesAdapter
from te_label.io.datasets.openlanev2 import OpenLaneV2Adapter, timestamp_us
from te_label.stages.detect.openlanev2 import OpenLaneV2Boxes


@pytest.fixture(scope="module")
def olv2(sample20):
    adapter = open_adapter("openlanev2", str(sample20 / "openlanev2"))
    return adapter, {k.frame_token: k for k in adapter.frame_keys()}


def test_keys_follow_the_info_files(olv2, sample20):
    adapter, keys = olv2
    infos = sorted((sample20 / "openlanev2").glob("train/*/info/*.json"))
    assert len(keys) == len(infos) == 18  # the sample leaves 2 of its 20 frames without an OpenLane-V2 file
    nus = NuScenesAdapter(sample20 / "nuscenes")
    scene_tokens = {k.scene_token for k in nus.frame_keys()}
    for p in infos:
        d = json.loads(p.read_text())
        key = keys[f"train/{d['segment_id']}/{d['timestamp']}"]
        assert key.scene == d["segment_id"] and key.scene_token == d["meta_data"]["source_id"] in scene_tokens
        assert key.timestamp_us == d["timestamp"]
    order = [(k.scene, k.timestamp_us) for k in adapter.frame_keys()]
    assert order == sorted(order)


def test_calibration_and_pose_match_the_nuscenes_tables(olv2, sample20):
    adapter, keys = olv2
    nus = NuScenesAdapter(sample20 / "nuscenes")
    by_cam_ts = {}
    for k in nus.frame_keys():
        f = nus.load_frame(k)
        by_cam_ts[f.camera("CAM_FRONT").timestamp_us] = f
    for key in list(keys.values())[:5]:
        frame = adapter.load_frame(key)
        ref = by_cam_ts[key.timestamp_us]
        a, b = frame.camera("CAM_FRONT"), ref.camera("CAM_FRONT")
        np.testing.assert_allclose(a.camera.K, b.camera.K, atol=1e-9)
        assert a.camera.ego_SE3_cam.allclose(b.camera.ego_SE3_cam, atol=1e-6) and a.world_SE3_ego.allclose(
            b.world_SE3_ego, atol=1e-6
        )
        assert (a.camera.width_px, a.camera.height_px) == (1600, 900) and a.image_path.is_file()
        assert a.image_relpath == f"train/{key.scene}/image/CAM_FRONT/{key.timestamp_us}.jpg"
        assert frame.lidar is None and frame.metadata["openlanev2.camera"] == "CAM_FRONT"
        assert frame.metadata["openlanev2.annotation"]["lane_centerline"]


def test_the_openlanev2_box_source_joins_its_frames(olv2, sample20):
    adapter, keys = olv2
    boxes = OpenLaneV2Boxes(sample20 / "openlanev2")
    n = 0
    for key in keys.values():
        frame = adapter.load_frame(key)
        dets = boxes.boxes_for(frame)
        ann = frame.metadata["openlanev2.annotation"]["traffic_element"]
        assert dets is not None and [d.te_id for d in dets] == [t["id"] for t in ann]
        n += len(dets)
    assert n > 0


def test_lifting_without_lidar_is_mono_and_says_so(sample20, tmp_path):
    from te_label.io.shards.reader import read_table
    from te_label.pipeline import load_config
    from te_label.runs.job import run_job

    out = tmp_path / "run"
    cfg = load_config(
        None,
        {
            "out": str(out),
            "dataset": "openlanev2",
            "dataroot": str(sample20 / "openlanev2"),
            "openlanev2": str(sample20 / "openlanev2"),
            "progress": False,
        },
    )
    run_job(cfg, log=lambda m: None)
    rows = read_table(out).to_pylist()
    assert len(rows) == 18 and {r["status"] for r in rows} == {"ok"}
    tes = [t for r in rows for t in r["tes"]]
    assert tes and all(t["depth_source"] == "mono" and t["num_lidar_points"] == 0 and t["center_lidar_m"] is None for t in tes)
    assert all(r["lidar_path"] is None and r["lidar_timestamp_us"] is None for r in rows)
    # mono depth against the sample's truth (joined by the CAM_FRONT timestamp)
    truth = pq.read_table(sample20 / "truth.parquet").to_pylist()
    nus = NuScenesAdapter(sample20 / "nuscenes")
    token_of_ts = {nus.load_frame(k).camera("CAM_FRONT").timestamp_us: k.frame_token for k in nus.frame_keys()}
    by_key = {(t["frame_token"], t["te_id"]): t for t in truth}
    pairs = [(t, by_key[(token_of_ts[r["timestamp_us"]], t["te_id"])]) for r in rows for t in r["tes"]]
    rel = np.array([abs(t["depth_m"] - g["depth_m"]) / g["depth_m"] for t, g in pairs])
    assert len(rel) == len(tes)
    # The size prior's depth is f L_prior / l_px: an element k times the prior's size is put at 1/k of its
    # depth. With the element's true size (the truth's size_ratio_to_prior) the depth is good to the
    # box's pixel error (the prior's own accuracy, 10% in the median); without it the median error is
    # at most the size spread's (|1/k - 1|) plus that 10%.
    ratio = np.array([g["size_ratio_to_prior"] for _, g in pairs])
    sized = np.array([abs(t["depth_m"] * k - g["depth_m"]) / g["depth_m"] for (t, g), k in zip(pairs, ratio)])
    assert np.median(sized) < 0.10, np.median(sized)
    assert np.median(rel) < np.median(np.abs(1 / ratio - 1)) + 0.10, (np.median(rel), np.median(np.abs(1 / ratio - 1)))


def _subset_a(sample20, root):
    """One sample frame rewritten in the subset_A layout: ring_front_center, a nanosecond timestamp."""
    src = sorted((sample20 / "openlanev2").glob("train/*/info/*.json"))[0]
    d = json.loads(src.read_text())
    ts_ns = 315967376899927209
    cam = d["sensor"].pop("CAM_FRONT")
    cam["image_path"] = f"val/00042/image/ring_front_center/{ts_ns}.jpg"
    d.update(
        segment_id="00042",
        timestamp=ts_ns,
        sensor={"ring_front_center": cam},
        meta_data={"source": "argoverse2", "source_id": "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca"},
    )
    info = root / "val" / "00042" / "info" / f"{ts_ns}.json"
    info.parent.mkdir(parents=True)
    info.write_text(json.dumps(d))
    (root / "val" / "00042" / "info" / f"{ts_ns}-ls.json").write_text("{}")  # map element bucket: ignored
    img = root / cam["image_path"]
    img.parent.mkdir(parents=True)
    Image.new("RGB", (1550, 2048), (80, 80, 80)).save(img)
    return ts_ns


def test_subset_a_layout(sample20, tmp_path):
    ts_ns = _subset_a(sample20, tmp_path)
    adapter = OpenLaneV2Adapter(tmp_path)
    (key,) = adapter.frame_keys()
    assert key.frame_token == f"val/00042/{ts_ns}" and key.timestamp_us == ts_ns // 1000 == timestamp_us(ts_ns)
    assert key.scene_token == "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca"  # the Argoverse 2 log, not a nuScenes token
    frame = adapter.load_frame(key)
    view = frame.camera("CAM_FRONT")  # the front camera of either subset
    assert view.image_relpath == f"val/00042/image/ring_front_center/{ts_ns}.jpg"
    assert (view.camera.width_px, view.camera.height_px) == (1550, 2048) and view.timestamp_us == ts_ns // 1000
    assert frame.metadata["openlanev2.camera"] == "ring_front_center"
    own = OpenLaneV2Adapter(tmp_path, cameras=("ring_front_center",)).load_frame(key)
    assert own.cameras[0].name == "ring_front_center"
    assert OpenLaneV2Adapter(tmp_path, version="val").frame_keys() == [key]
    with pytest.raises(DatasetError, match="no <split>/<segment>/info"):
        OpenLaneV2Adapter(tmp_path, version="train")


def test_bad_input_names_the_file(sample20, tmp_path):
    root = tmp_path / "olv2"
    shutil.copytree(sample20 / "openlanev2", root)
    infos = sorted(root.glob("train/*/info/*.json"))
    infos[1].write_text("{not json")
    d = json.loads(infos[2].read_text())
    (root / d["sensor"]["CAM_FRONT"]["image_path"]).unlink()
    adapter = OpenLaneV2Adapter(root)
    keys = {k.frame_token: k for k in adapter.frame_keys()}
    tok = lambda p: f"train/{p.parts[-3]}/{p.stem}"  # noqa: E731
    with pytest.raises(FrameError, match="cannot be read") as exc:
        adapter.load_frame(keys[tok(infos[1])])
    assert str(infos[1]) in str(exc.value)
    with pytest.raises(FrameError, match="CAM_FRONT image is missing"):
        adapter.load_frame(keys[tok(infos[2])])
    with pytest.raises(FrameError, match="no camera 'CAM_BACK'"):
        OpenLaneV2Adapter(root, cameras=("CAM_BACK",)).load_frame(keys[tok(infos[0])])
    with pytest.raises(DatasetError, match="not an OpenLane-V2 dataroot"):
        OpenLaneV2Adapter(sample20 / "nuscenes")


def test_real_openlanev2_frame(nuscenes_mini_olv2):
    adapter = OpenLaneV2Adapter(nuscenes_mini_olv2)
    (key,) = adapter.frame_keys()
    assert key.scene_token == "f216c7c85f625e81bbf85bd03cd01f57" and key.timestamp_us == 1532402927612460
    frame = adapter.load_frame(key)
    cam = frame.camera("CAM_FRONT").camera
    assert (cam.width_px, cam.height_px) == (1600, 900) and cam.fx_px == pytest.approx(1266.417203046554)
    dets = OpenLaneV2Boxes(nuscenes_mini_olv2).boxes_for(frame)
    assert [d.te_id for d in dets] == ["0", "1", "2", "3", "4"] and [d.class_id for d in dets] == [2, 1, 2, 2, 1]


def test_real_frame_sees_the_world_as_the_nuscenes_keyframe_does(nuscenes_mini, nuscenes_mini_olv2):
    """The real OpenLane-V2 frame (camera -> ego extrinsic, ego -> global pose at the camera's time) and its
    nuScenes keyframe put the keyframe's LiDAR points on the same CAM_FRONT pixels: the two adapters read
    one camera and one pose in the same frames."""
    from dataclasses import replace

    from te_label.stages.lift import project_to_camera

    nus = NuScenesAdapter(nuscenes_mini)
    nus_frame = nus.load_frame(nus.frame_keys()[0])
    olv2 = OpenLaneV2Adapter(nuscenes_mini_olv2)
    (key,) = olv2.frame_keys()
    view = olv2.load_frame(key).camera("CAM_FRONT")
    assert view.timestamp_us == nus_frame.camera("CAM_FRONT").timestamp_us
    points = nus_frame.lidar.load()
    seen_by_olv2 = replace(nus_frame, cameras=(view,))  # the keyframe's sweep, OpenLane-V2's camera and pose
    a = project_to_camera(points, nus_frame.cam_SE3_lidar("CAM_FRONT"), nus_frame.camera("CAM_FRONT").camera)
    b = project_to_camera(points, seen_by_olv2.cam_SE3_lidar("CAM_FRONT"), view.camera)
    assert len(a.index) > 2500 and np.array_equal(a.index, b.index)
    np.testing.assert_allclose(b.uv_px, a.uv_px, atol=1e-6)  # the info file copies the tables; the LiDAR-time pose: 13 px off
