"""Reliability of the dataset adapters (issue 19): .pcd bodies that disagree with their header, duplicate tokens.

NAVSIM .pcd files are written here as the fixture writes them (pypcd4, binary and ascii); the duplicate
token cases edit a fixture written in each dataset's official layout.
"""

from __future__ import annotations

import io
import shutil
from pathlib import Path

import navsim_fixture as nf
import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import need, run_cli

from te_label.foundation.errors import DatasetError, FrameError
from te_label.io.datasets.navsim import NavsimAdapter, load_merged_pcd
from te_label.io.shards.reader import shard_files

REPO = Path(__file__).resolve().parents[1]


def _pcd_bytes(n: int, encoding: str) -> tuple[bytes, np.ndarray]:
    from pypcd4 import Encoding, PointCloud

    cloud = np.random.default_rng(n).uniform(-20, 20, (n, 6)).astype(np.float32)
    buf = io.BytesIO()
    PointCloud.from_points(cloud, nf.PCD_FIELDS, (np.float32,) * 6).save(buf, encoding=Encoding(encoding))
    return buf.getvalue(), cloud


@pytest.fixture
def pcd_case(tmp_path):
    need("pypcd4", extra="pointcloud")
    return tmp_path / "MergedPointCloud" / "tok.pcd"


def _write(path, data: bytes):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def test_whole_pcd_reads_every_point(pcd_case):
    for enc in ("binary", "ascii", "binary_compressed"):
        data, cloud = _pcd_bytes(50, enc)
        pts = load_merged_pcd(_write(pcd_case, data), "f0")
        assert pts.shape == (50, 6) and np.allclose(pts[:, :3], cloud[:, :3], atol=1e-4), enc


@pytest.mark.parametrize("cut_points", [10.0, 10.5])  # a whole number of records (pypcd4 alone reads 40), or mid-record
def test_binary_pcd_with_fewer_points_than_its_header_is_a_frame_error(pcd_case, cut_points):
    data, _ = _pcd_bytes(50, "binary")
    record = 6 * 4
    path = _write(pcd_case, data[: len(data) - int(cut_points * record)])
    with pytest.raises(FrameError) as info:
        load_merged_pcd(path, "f0")
    msg = str(info.value)
    assert "frame f0" in msg and str(path) in msg and "fewer points than its header says" in msg, msg
    assert "POINTS 50 (1200 B of 24 B records)" in msg and f"({50 - int(np.ceil(cut_points))} whole points)" in msg, msg


def test_binary_pcd_trailing_bytes_are_ignored_as_nuplans_reader_does(pcd_case):
    data, cloud = _pcd_bytes(50, "binary")
    pts = load_merged_pcd(_write(pcd_case, data + b"\x00" * 100), "f0")
    assert pts.shape == (50, 6) and np.allclose(pts[:, :3], cloud[:, :3])


@pytest.mark.parametrize("rows, word", [(45, "fewer"), (53, "more")])
def test_ascii_pcd_with_another_row_count_than_its_header_is_a_frame_error(pcd_case, rows, word):
    data, _ = _pcd_bytes(50, "ascii")
    head, body = data.split(b"DATA ascii\n")
    lines = body.splitlines(keepends=True)
    lines = lines[:rows] if rows < 50 else lines + lines[: rows - 50]
    path = _write(pcd_case, head + b"DATA ascii\n" + b"".join(lines))
    with pytest.raises(
        FrameError,
        match=f"frame f0: LiDAR .pcd holds {word} points than its header says: POINTS 50 but its ascii body has {rows} rows",
    ):
        load_merged_pcd(path, "f0")


def test_pcd_points_must_equal_width_times_height(pcd_case):
    data, _ = _pcd_bytes(50, "binary")
    path = _write(pcd_case, data.replace(b"WIDTH 50\n", b"WIDTH 40\n", 1))
    with pytest.raises(FrameError, match=r"POINTS 50 but WIDTH x HEIGHT = 40 x 1 = 40"):
        load_merged_pcd(path, "f0")


def test_a_short_pcd_in_a_run_is_that_frames_error_row(tmp_path, monkeypatch):
    need("pypcd4", extra="pointcloud")
    monkeypatch.setenv("TE_LABEL_CACHE_DIR", str(tmp_path / "cache"))
    fx = nf.write_navsim_fixture(tmp_path / "openscene")
    a = NavsimAdapter(fx.root)
    keys = a.frame_keys()
    victim = keys[2]
    pcd = a.load_frame(victim).lidar.path
    data = pcd.read_bytes()
    pcd.write_bytes(data[: len(data) - 24 * 7])  # 7 whole points fewer than POINTS
    out = tmp_path / "run"
    boxes = fx.write_boxes(tmp_path / "boxes.jsonl")
    run_cli(*nf.run_argv(fx.root, boxes, out), check=True)
    rows = {r["frame_token"]: r for f in shard_files(out) for r in pq.read_table(f).to_pylist()}
    bad = rows[victim.frame_token]
    assert bad["status"] == "error", bad
    assert victim.frame_token in bad["error"] and str(pcd) in bad["error"] and "fewer points than its header says" in bad["error"]
    assert all(r["status"] in ("ok", "no_annotation") for t, r in rows.items() if t != victim.frame_token), rows
    assert len(rows) == len(keys)


# -- duplicate tokens: a dataset error naming the file and the token (exit 3, the wording of nuScenes' check) --


def test_navsim_duplicate_frame_token_is_a_dataset_error(tmp_path, monkeypatch):
    import pickle

    need("pypcd4", extra="pointcloud")
    monkeypatch.setenv("TE_LABEL_CACHE_DIR", str(tmp_path / "cache"))
    fx = nf.write_navsim_fixture(tmp_path / "openscene")
    log_a, log_b = list(nf.LOGS)
    pkl_a = fx.root / "navsim_logs" / nf.SPLIT / f"{log_a}.pkl"
    pkl_b = fx.root / "navsim_logs" / nf.SPLIT / f"{log_b}.pkl"
    frames_a = pickle.loads(pkl_a.read_bytes())
    frames_b = pickle.loads(pkl_b.read_bytes())
    token = frames_a[1]["token"]
    pkl_b.write_bytes(pickle.dumps([*frames_b, dict(frames_b[0], token=token)]))  # another log holds it too
    out = tmp_path / "run"
    proc = run_cli("run", "--dataset", "navsim", "--dataroot", fx.root, "--boxes", fx.write_boxes(tmp_path / "b.jsonl"),
                   "--out", out, "--no-progress")  # fmt: skip
    assert proc.returncode == 3, proc.stderr
    assert f"frame token {token} appears more than once" in proc.stderr, proc.stderr
    assert str(pkl_a) in proc.stderr and str(pkl_b) in proc.stderr, proc.stderr
    pkl_b.write_bytes(pickle.dumps(frames_b))
    pkl_a.write_bytes(pickle.dumps([*frames_a, frames_a[0]]))  # twice in one pickle
    with pytest.raises(DatasetError, match=f"{pkl_a.name}: frame token {frames_a[0]['token']} appears more than once"):
        NavsimAdapter(fx.root)


@pytest.mark.parametrize("how", ["second copy", "leading zero", "both -ls"])
def test_openlanev2_two_info_files_for_one_frame_are_a_dataset_error(tmp_path, how):
    import olv2_fixture

    from te_label.io.datasets.openlanev2 import OpenLaneV2Adapter

    root = tmp_path / "olv2"
    olv2_fixture.build(root, images=False)
    info = next(p for p in sorted((root / "train").glob("*/info/*.json")) if not p.stem.endswith("-ls"))
    split, segment, ts = info.parts[-4], info.parts[-3], info.stem
    if how == "second copy":
        twin = root / "backup" / split / segment / "info" / info.name
    elif how == "leading zero":
        twin = info.with_name(f"0{info.name}")
    else:  # two -ls.json of one frame (beside its .json, which stays legitimate)
        if not info.with_name(f"{ts}-ls.json").exists():
            shutil.copy(info, info.with_name(f"{ts}-ls.json"))
        info = info.with_name(f"{ts}-ls.json")
        twin = info.with_name(f"0{ts}-ls.json")
    twin.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(info, twin)
    with pytest.raises(DatasetError) as exc:
        OpenLaneV2Adapter(root)
    msg = str(exc.value)
    assert f"frame {split}/{segment}/{int(ts)} appears more than once" in msg, msg
    assert str(info) in msg and str(twin) in msg, msg
    assert exc.value.exit_code == 3


def test_openlanev2_a_frame_with_its_ls_twin_is_one_frame(tmp_path):
    import olv2_fixture

    from te_label.io.datasets.openlanev2 import OpenLaneV2Adapter

    root = tmp_path / "olv2"
    olv2_fixture.build(root, images=False)
    for ls in root.rglob("info/*-ls.json"):
        ls.unlink()
    keys = OpenLaneV2Adapter(root).frame_keys()
    for info in root.rglob("info/*.json"):
        shutil.copy(info, info.with_name(f"{info.stem}-ls.json"))
    assert OpenLaneV2Adapter(root).frame_keys() == keys and len(keys) == len({k.frame_token for k in keys})


def test_bench2drive_duplicate_anno_frame_is_a_dataset_error_and_a_duplicate_actor_a_frame_error(tmp_path):
    import gzip
    import json

    from bench2drive_fixture import ROUTE, write_route

    from te_label.io.datasets.bench2drive import Bench2DriveAdapter

    need("laspy", extra="pointcloud")
    root = tmp_path / "b2d"
    write_route(root / "v1")
    anno = root / "v1" / ROUTE / "anno"
    twin = anno / "1.json.gz"
    shutil.copy(anno / "00001.json.gz", twin)
    out = tmp_path / "run"
    boxes = tmp_path / "boxes.jsonl"
    boxes.write_text("")
    proc = run_cli("run", "--dataset", "bench2drive", "--dataroot", root, "--boxes", boxes, "--out", out, "--no-progress")
    assert proc.returncode == 3, proc.stderr
    assert f"frame v1/{ROUTE}/00001 appears more than once" in proc.stderr, proc.stderr
    assert str(twin) in proc.stderr and str(anno / "00001.json.gz") in proc.stderr, proc.stderr
    twin.unlink()
    path = anno / "00002.json.gz"
    data = json.loads(gzip.decompress(path.read_bytes()))
    lights = [i for i, b in enumerate(data["bounding_boxes"]) if b.get("class") == "traffic_light"]
    dup = data["bounding_boxes"][lights[1]]["id"] = data["bounding_boxes"][lights[0]]["id"]
    path.write_bytes(gzip.compress(json.dumps(data).encode()))
    a = Bench2DriveAdapter(root)
    keys = a.frame_keys()
    a.load_frame(keys[1])  # the other frames are unaffected
    with pytest.raises(FrameError) as exc:
        a.load_frame(keys[2])
    msg = str(exc.value)
    assert f"frame v1/{ROUTE}/00002" in msg and str(path) in msg and f"actor id {dup}" in msg, msg
    assert "appears more than once in the frame" in msg
