"""Bench2Drive HD map and what it decides: the restricted unpickler, centerlines in the ego frame,
LCLC from Topology, LCTE at the stop line (moving and waiting), facing from the lane direction,
depth-image visibility, and route keys of same-named clips."""

from __future__ import annotations

import gzip
import json
import os
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from bench2drive_fixture import LANES, ROUTE, TOWN, map_dict, write_map, write_route

from te_label.foundation.errors import DatasetError, FrameError
from te_label.io.datasets.bench2drive import Bench2DriveAdapter, export_native_boxes, project_native
from te_label.io.datasets.bench2drive_map import MAP_STEP_M, load_town_map, read_map_array
from te_label.stages.topo.graph import extract
from te_label.stages.topo.sources import graph_from_bench2drive


@pytest.fixture(scope="module")
def b2d_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("b2dmap")
    write_route(root / "v1")
    write_map(root)
    return root


@pytest.fixture(scope="module")
def frames(b2d_root):
    adapter = Bench2DriveAdapter(b2d_root)
    return [adapter.load_frame(k) for k in adapter.frame_keys()]


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("echo should-not-run",))


def test_map_loads_through_the_restricted_unpickler_and_refuses_other_globals(b2d_root, tmp_path, capfd):
    path = b2d_root / "maps" / f"{TOWN}_HD_map.npz"
    arr = read_map_array(path)
    assert arr.shape == (len({r for r, _ in LANES}), 2) and arr.dtype == object
    # the same content np.load(allow_pickle=True) gives, without running anything
    ref = np.load(path, allow_pickle=True)["arr"]
    assert [row[0] for row in arr] == [row[0] for row in ref] and arr[0][1].keys() == ref[0][1].keys()
    town = load_town_map(path)
    assert town.num_segments == len(LANES) and set(town.seg_ids) == {f"{r}:{l}" for r, l in LANES}
    spacing = np.linalg.norm(np.diff(town.segment_points(town.seg_ids.index("12:-1"))[:, :2], axis=0), axis=1)
    assert np.allclose(spacing, MAP_STEP_M, atol=1e-6)  # 0.05 m recorded, kept every 0.5 m
    assert load_town_map(path) is town  # a town is loaded once

    bad = map_dict()
    bad[12]["Trigger_Volumes"][0]["Type"] = _RunsCode()
    bad_root = tmp_path / "bad"
    bad_path = write_map(bad_root, lane_marking_dict=bad)
    with pytest.raises(DatasetError, match="refusing global") as exc:
        read_map_array(bad_path)
    assert str(bad_path) in str(exc.value) and "system" in str(exc.value)
    assert "should-not-run" not in capfd.readouterr().out  # refused before anything ran
    # a frame of a town whose map is refused fails with the frame and the file named
    shutil.copytree(b2d_root / "v1", bad_root / "v1")
    adapter = Bench2DriveAdapter(bad_root)
    with pytest.raises(FrameError, match="refusing global") as fexc:
        adapter.load_frame(adapter.frame_keys()[0])
    assert str(bad_path) in str(fexc.value) and f"v1/{ROUTE}/00000" in str(fexc.value)
    (bad_root / "maps" / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match="cannot be read"):
        read_map_array(bad_root / "maps" / "junk.npz")


def test_centerlines_in_the_ego_frame_and_lclc_from_topology(frames):
    f0, f1 = frames[0], frames[1]
    g0 = graph_from_bench2drive(f0.metadata)
    lanes = {l.lane_id: l for l in g0.lanes}
    assert set(lanes) == {f"{r}:{l}" for r, l in LANES}  # all within 50 m
    ego = lanes["12:-1"].points_ego_m
    np.testing.assert_allclose(ego[:, 1:], 0.0, atol=1e-6)  # under the ego, along x
    assert ego[0, 0] == pytest.approx(-30.0, abs=1e-6) and ego[-1, 0] == pytest.approx(18.0, abs=1e-6)
    right = lanes["12:-2"].points_ego_m
    np.testing.assert_allclose(right[:, 1], -3.5, atol=1e-6)  # CARLA y +3.5 (right) -> -3.5 (y left)
    assert lanes["100:-1"].is_intersection_or_connector and not lanes["12:-1"].is_intersection_or_connector
    # the left turn (CARLA towards -y) ends on the left (+y) in te-label's ego frame
    assert lanes["102:-1"].points_ego_m[-1, :2] == pytest.approx((28.0, 10.0), abs=1e-6)
    # LCLC is the map's Topology (keys in the map; road 30 and None are not)
    expected = {
        (f"{r}:{l}", f"{t[0]}:{t[1]}")
        for (r, l), (_, _, topo) in LANES.items()
        for t in topo
        if t is not None and tuple(t) in LANES
    }
    assert set(g0.lclc) == expected
    # frame 1: the ego 2 m further, the same lane 2 m nearer
    lanes1 = {l.lane_id: l for l in graph_from_bench2drive(f1.metadata).lanes}
    assert lanes1["12:-1"].points_ego_m[-1, 0] == pytest.approx(16.0, abs=1e-6)
    sub = extract(g0)
    assert sub.ego_lane_id == "12:-1" and sub.ego_lane_distance_m == pytest.approx(0.0, abs=1e-6)
    assert {(c.lane_id, c.direction) for c in sub.connected} == {("100:-1", "straight"), ("102:-1", "left")}


def test_lcte_links_the_light_to_the_lanes_ending_at_its_stop_line_moving_and_waiting(frames, b2d_root, tmp_path):
    for f in frames:  # frame 2: the ego waits at the red light, upstream's affects_ego is off
        g = graph_from_bench2drive(f.metadata)
        edges = {(e.lane_id, e.te_id) for e in g.lcte}
        # 101's trigger volume covers both approach lanes (the map's trigger volume points), both heads
        assert {("12:-1", "101.0"), ("12:-1", "101.1"), ("12:-2", "101.0"), ("12:-2", "101.1")} <= edges
        assert ("13:1", "102") in edges and ("20:-1", "103") in edges and ("12:-1", "106") in edges
        assert not any(te in ("102", "103") and lane.startswith("12:") for lane, te in edges)
        sub = extract(g)
        assert [gv.te_id for gv in sub.governing] == ["101.0", "101.1", "106"]
    assert not any(t.affects_ego for t in frames[2].metadata["bench2drive.traffic_elements"] if t.kind == "traffic_light")
    # without the map only affects_ego links a light, and not while the ego waits
    adapter = Bench2DriveAdapter(b2d_root, maps=tmp_path)  # an empty maps folder
    waiting = adapter.load_frame(adapter.frame_keys()[2])
    assert "bench2drive.map_graph" not in waiting.metadata and waiting.metadata["bench2drive.map_path"] is None
    assert extract(graph_from_bench2drive(waiting.metadata)).governing == ()


def test_facing_from_the_lane_direction_drops_edge_on_and_back_facing_lights(frames, b2d_root, tmp_path):
    f0 = frames[0]
    kept = {p.te.te_id: p for p in project_native(f0, min_visible_fraction=0.0, max_facing_deg=180.0)}
    assert kept["102"].facing_angle_deg == pytest.approx(173.0, abs=1.0)  # seen from behind
    assert kept["103"].facing_angle_deg == pytest.approx(74.7, abs=1.0)  # edge-on
    assert kept["101.0"].facing_angle_deg < 10 and kept["101.0"].te.facing_source == "hd_map"
    assert {p.te.te_id for p in project_native(f0, min_visible_fraction=0.0)} == {"101.0", "101.1", "106"}
    assert {p.te.te_id for p in project_native(f0, min_visible_fraction=0.0, max_facing_deg=80.0)} == {
        "101.0",
        "101.1",
        "106",
        "103",
    }
    # the head -> trigger-volume proxy (no map) lets both through: the HD map is what drops them
    adapter = Bench2DriveAdapter(b2d_root, maps=tmp_path)
    proxy = {p.te.te_id: p for p in project_native(adapter.load_frame(adapter.frame_keys()[0]), min_visible_fraction=0.0)}
    assert {"102", "103"} <= set(proxy) and proxy["102"].te.facing_source == "trigger_volume"


def test_visibility_from_the_depth_images(frames, b2d_root, tmp_path):
    f0 = frames[0]
    measured = {p.te.te_id: p.visible_fraction for p in project_native(f0, min_visible_fraction=1e-9, max_facing_deg=180.0)}
    assert "106" not in measured  # hidden by the truck: no box pixel is unhidden
    every = {p.te.te_id: p for p in project_native(f0, min_visible_fraction=0.0, max_facing_deg=180.0)}
    assert every["106"].visible_fraction is None  # threshold 0: not tested, kept
    assert measured["101.0"] == 1.0 and measured["101.1"] == 1.0 and measured["102"] == 1.0
    # the depth PNG is data_collect.py's: 8-bit metres, the head's face at round(19.0), the truck at 13
    from PIL import Image

    depth = np.asarray(Image.open(b2d_root / "v1" / ROUTE / "camera" / "depth_front" / "00000.png"))
    assert depth.dtype == np.uint8 and depth[248, 978] == 19 and depth[0, 0] == 255
    box106 = every["106"].box
    assert depth[int(box106.y_min_px + 2), int((box106.x_min_px + box106.x_max_px) / 2)] == 13
    # a partly hidden head: the truck's depth pasted over the left half of 101.0's box
    work = tmp_path / "partial"
    shutil.copytree(b2d_root, work)
    png = work / "v1" / ROUTE / "camera" / "depth_front" / "00000.png"
    img = np.array(Image.open(png))
    b = every["101.0"].box
    mid = int(round((b.x_min_px + b.x_max_px) / 2))
    img[int(b.y_min_px) : int(np.ceil(b.y_max_px)) + 1, int(b.x_min_px) - 1 : mid] = 13
    Image.fromarray(img).save(png)
    adapter = Bench2DriveAdapter(work)
    part = {
        p.te.te_id: p.visible_fraction
        for p in project_native(adapter.load_frame(adapter.frame_keys()[0]), min_visible_fraction=0.0 + 1e-9)
    }
    assert part["101.0"] == pytest.approx(0.5, abs=0.05)
    assert "101.0" not in {
        p.te.te_id for p in project_native(adapter.load_frame(adapter.frame_keys()[0]), min_visible_fraction=0.6)
    }
    # a missing depth image: the frame is named and skipped, the others go on
    png.unlink()
    res = export_native_boxes(work, tmp_path / "out")
    assert (
        res["frames"] == 2
        and len(res["errors"]) == 1
        and str(png) in res["errors"][0]
        and f"v1/{ROUTE}/00000" in res["errors"][0]
    )
    assert res["dropped"]["occluded"] == 2 and res["boxes"] == 4
    truth = pq.read_table(tmp_path / "out" / "truth.parquet").to_pylist()
    assert {t["visible_fraction"] for t in truth} == {1.0}
    res0 = export_native_boxes(work, tmp_path / "out0", min_visible_fraction=0.0)  # no test: no depth needed
    assert res0["errors"] == [] and res0["boxes"] == 9  # 101.0, 101.1 and the hidden 106 in 3 frames


def test_same_named_routes_under_different_parents_stay_apart(tmp_path):
    root = tmp_path / "b2d"
    write_route(root / "v1" / "TrafficLightA", frames=1)
    write_route(root / "v1" / "TrafficLightB", frames=1)
    write_map(root)
    adapter = Bench2DriveAdapter(root)
    keys = adapter.frame_keys()
    assert [k.frame_token for k in keys] == [f"v1/TrafficLightA/{ROUTE}/00000", f"v1/TrafficLightB/{ROUTE}/00000"]
    assert len({k.scene_token for k in keys}) == 2
    views = [adapter.load_frame(k).cameras[0] for k in keys]
    assert [v.image_relpath for v in views] == [f"v1/TrafficLight{s}/{ROUTE}/camera/rgb_front/00000.jpg" for s in "AB"]
    assert all((root / v.image_relpath) == v.image_path for v in views)
    # a scene is named by its path (or by its folder name: both routes)
    assert len(Bench2DriveAdapter(root, scenes=[f"v1/TrafficLightB/{ROUTE}"]).frame_keys()) == 1
    assert len(Bench2DriveAdapter(root, scenes=[ROUTE]).frame_keys()) == 2
    # the dataroot may also be v1, a scenario folder or the route itself (maps beside v1 or above)
    assert [k.frame_token for k in Bench2DriveAdapter(root / "v1" / "TrafficLightA").frame_keys()] == [f"{ROUTE}/00000"]
    solo = Bench2DriveAdapter(root / "v1" / "TrafficLightA" / ROUTE)
    frame = solo.load_frame(solo.frame_keys()[0])
    assert solo.frame_keys()[0].frame_token == f"{ROUTE}/00000" and frame.cameras[0].image_relpath == "camera/rgb_front/00000.jpg"
    assert frame.metadata["bench2drive.map_path"] == str(root / "maps" / f"{TOWN}_HD_map.npz")
    v1 = Bench2DriveAdapter(root / "v1")
    assert v1.load_frame(v1.frame_keys()[0]).metadata["bench2drive.map_path"] is not None


def test_malformed_light_boxes_name_the_frame(tmp_path):
    route = write_route(tmp_path / "r", frames=1)
    anno_path = route / "anno" / "00000.json.gz"
    with gzip.open(anno_path, "rt") as fh:
        anno = json.load(fh)
    next(b for b in anno["bounding_boxes"] if b.get("id") == "101")["light_boxes"] = [{"location": "x"}]
    with gzip.open(anno_path, "wt") as fh:
        json.dump(anno, fh)
    adapter = Bench2DriveAdapter(tmp_path / "r")
    with pytest.raises(FrameError, match="head 0 is malformed") as exc:
        adapter.load_frame(adapter.frame_keys()[0])
    assert str(anno_path) in str(exc.value)


def test_an_affects_ego_light_the_map_cannot_place_still_governs_the_ego_lane(tmp_path):
    root = tmp_path / "b2d"
    route = write_route(root / "v1", frames=1)
    write_map(root)
    anno_path = route / "anno" / "00000.json.gz"
    with gzip.open(anno_path, "rt") as fh:
        anno = json.load(fh)
    light = next(b for b in anno["bounding_boxes"] if b.get("id") == "101")
    light["trigger_volume_location"] = [light["location"][0] + 60.0, light["location"][1], 0.0]  # 60 m off any lane
    with gzip.open(anno_path, "wt") as fh:
        json.dump(anno, fh)
    adapter = Bench2DriveAdapter(root)
    frame = adapter.load_frame(adapter.frame_keys()[0])
    assert not any(te.startswith("101") for _, te in frame.metadata["bench2drive.map_graph"].lcte)
    tes = {t.te_id: t for t in frame.metadata["bench2drive.traffic_elements"]}
    assert tes["101.0"].facing_source == "trigger_volume"  # no lane to take the facing from: the proxy
    edges = {(e.lane_id, e.te_id) for e in graph_from_bench2drive(frame.metadata).lcte}
    assert {("12:-1", "101.0"), ("12:-1", "101.1"), ("12:-1", "106")} <= edges
    assert not any(lane == "12:-2" and te.startswith("101") for lane, te in edges)


def test_cli_thresholds_reach_the_projection(b2d_root, tmp_path):
    from conftest import run_cli

    out = tmp_path / "loose"
    proc = run_cli("bench2drive-boxes", b2d_root, "--out", out, "--min-visible", "0", "--max-facing-deg", "80", check=True)
    # the hidden 106 and the edge-on 103 (74-75 degrees) are kept; the back-facing 102 is not
    assert (
        "3 frame(s), 12 box(es)" in proc.stdout
        and "dropped: 3 behind_or_far, 3 facing_away, 0 outside_image, 0 occluded" in proc.stdout
    )
    truth = pq.read_table(out / "truth.parquet").to_pylist()
    assert {t["te_id"] for t in truth} == {"101.0", "101.1", "106", "103"} and {t["visible_fraction"] for t in truth} == {None}
    bad = run_cli("bench2drive-boxes", b2d_root, "--out", tmp_path / "bad", "--min-visible", "1.5")
    assert bad.returncode != 0 and "min_visible_fraction" in (bad.stdout + bad.stderr)
