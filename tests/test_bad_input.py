"""Each kind of bad input gives a clear error naming the frame and file; the rest of the run goes on."""

import json
import shutil

import numpy as np
import pytest
from conftest import run_cli

from te_label.io.datasets.nuscenes import NuScenesAdapter
from te_label.io.shards.reader import read_table
from te_label.pipeline import load_config
from te_label.runs.job import run_job


def _run(sample, out, **over):
    cfg = load_config(
        None,
        {
            "out": str(out),
            "dataroot": str(sample / "nuscenes"),
            "openlanev2": str(sample / "openlanev2"),
            "progress": False,
            **over,
        },
    )
    summary = run_job(cfg, log=lambda m: None)
    return summary, {r["frame_token"]: r for r in read_table(out).to_pylist()}


def _frames(sample):
    adapter = NuScenesAdapter(sample / "nuscenes")
    return [adapter.load_frame(k) for k in adapter.frame_keys()]


def _annotated_with_tes(sample):
    """(frame, info path) of the frames whose OpenLane-V2 file lists at least one TE."""
    out = []
    for f in _frames(sample):
        ts = f.camera("CAM_FRONT").timestamp_us
        for p in (sample / "openlanev2").rglob(f"info/{ts}.json"):
            if json.loads(p.read_text())["annotation"]["traffic_element"]:
                out.append((f, p))
    return out


def _check_one_error(rows, summary, token, *needles):
    bad = rows[token]
    assert bad["status"] == "error", bad
    assert token in bad["error"]
    for n in needles:
        assert n in bad["error"], (n, bad["error"])
    others = [r for t, r in rows.items() if t != token]
    assert others and all(r["status"] in ("ok", "no_annotation") for r in others)
    assert summary.num_errors == 1
    assert len(rows) == summary.frames_planned


def _victim(sample):
    frame, _ = _annotated_with_tes(sample)[0]
    return frame


def test_missing_image(sample6_copy, tmp_path):
    f = _victim(sample6_copy)
    path = f.camera("CAM_FRONT").image_path
    path.unlink()
    summary, rows = _run(sample6_copy, tmp_path / "o")
    _check_one_error(rows, summary, f.key.frame_token, "image is missing", str(path))


@pytest.mark.parametrize("how", ["garbage", "truncated"])
def test_unreadable_image(sample6_copy, tmp_path, how):
    f = _victim(sample6_copy)
    path = f.camera("CAM_FRONT").image_path
    data = path.read_bytes()
    path.write_bytes(b"not a jpeg at all" * 10 if how == "garbage" else data[: len(data) // 3])
    summary, rows = _run(sample6_copy, tmp_path / "o")
    _check_one_error(rows, summary, f.key.frame_token, "cannot be decoded", str(path))


def test_missing_lidar(sample6_copy, tmp_path):
    """A frame with its image and no LiDAR file is lifted from the image alone, flagged; --require-lidar: an error."""
    f = _victim(sample6_copy)
    _, before = _run(sample6_copy, tmp_path / "full")
    f.lidar.path.unlink()
    summary, rows = _run(sample6_copy, tmp_path / "o")
    r = rows[f.key.frame_token]
    assert r["status"] == "ok" and r["lidar_status"] == "missing" and r["num_tes"] == before[f.key.frame_token]["num_tes"] > 0
    assert all(te["depth_source"] == "mono" and te["num_lidar_points"] == 0 for te in r["tes"])
    assert any(te["depth_source"] == "lidar" for te in before[f.key.frame_token]["tes"])  # it had LiDAR support
    assert (
        not any(row["lidar_status"] not in ("ok", None) for t, row in rows.items() if t != f.key.frame_token)
        and summary.num_errors == 0
    )
    summary, rows = _run(sample6_copy, tmp_path / "o2", require_lidar=True)
    _check_one_error(rows, summary, f.key.frame_token, "LiDAR file is missing", str(f.lidar.path))


def test_lidar_size_not_a_multiple_of_the_record(sample6_copy, tmp_path):
    f = _victim(sample6_copy)
    with f.lidar.path.open("ab") as fh:
        fh.write(b"\0" * 7)
    summary, rows = _run(sample6_copy, tmp_path / "o")
    _check_one_error(rows, summary, f.key.frame_token, "not a multiple of the 20 B record", str(f.lidar.path))


def test_non_finite_lidar_points(sample6_copy, tmp_path):
    f = _victim(sample6_copy)
    pts = np.fromfile(f.lidar.path, dtype=np.float32).reshape(-1, 5)
    pts[10, 0] = np.nan
    pts[20, 2] = np.inf
    pts.tofile(f.lidar.path)
    summary, rows = _run(sample6_copy, tmp_path / "o")
    _check_one_error(rows, summary, f.key.frame_token, "2 non-finite (NaN/inf) points, first at index 10", str(f.lidar.path))


def _give_frame_own_camera_calib(sample, frame, mutate):
    root = sample / "nuscenes" / "v1.0-mini"
    cs = json.loads((root / "calibrated_sensor.json").read_text())
    sd = json.loads((root / "sample_data.json").read_text())
    row = next(r for r in sd if r["sample_token"] == frame.key.frame_token and r["filename"].startswith("samples/CAM_FRONT/"))
    calib = dict(next(c for c in cs if c["token"] == row["calibrated_sensor_token"]))
    calib["token"] = "f" * 32
    mutate(calib)
    cs.append(calib)
    row["calibrated_sensor_token"] = calib["token"]
    (root / "calibrated_sensor.json").write_text(json.dumps(cs))
    (root / "sample_data.json").write_text(json.dumps(sd))
    return root / "calibrated_sensor.json"


@pytest.mark.parametrize(
    "mutate,needle",
    [
        (lambda c: c.__setitem__("camera_intrinsic", [[float("nan"), 0, 800], [0, 1266, 450], [0, 0, 1]]), "not finite"),
        (lambda c: c.__setitem__("camera_intrinsic", [[0, 0, 0], [0, 0, 0], [0, 0, 1]]), "singular"),
        (lambda c: c.__setitem__("rotation", [0, 0, 0, 0]), "zero norm"),
        (lambda c: c.__setitem__("translation", [1.7, float("inf"), 1.5]), "not finite"),
    ],
    ids=["nan-K", "singular-K", "zero-quaternion", "inf-translation"],
)
def test_bad_calibration(sample6_copy, tmp_path, mutate, needle):
    f = _victim(sample6_copy)
    table = _give_frame_own_camera_calib(sample6_copy, f, mutate)
    summary, rows = _run(sample6_copy, tmp_path / "o")
    _check_one_error(rows, summary, f.key.frame_token, needle, str(table))


@pytest.mark.parametrize(
    "points,attribute,needle",
    [
        ([[500, 100], [510, 140]], 13, "unknown traffic-element class id 13"),
        ([[500, 100], [510, 140]], -1, "unknown traffic-element class id -1"),
    ],
    ids=["class-13", "class-minus-1"],
)
def test_bad_boxes(sample6_copy, tmp_path, points, attribute, needle):
    frame, info_path = _annotated_with_tes(sample6_copy)[0]
    info = json.loads(info_path.read_text())
    info["annotation"]["traffic_element"][0].update(points=points, attribute=attribute)
    info_path.write_text(json.dumps(info))
    summary, rows = _run(sample6_copy, tmp_path / "o")
    _check_one_error(rows, summary, frame.key.frame_token, needle)
    assert str(info_path) in rows[frame.key.frame_token]["error"] or "CAM_FRONT" in rows[frame.key.frame_token]["error"]


@pytest.mark.parametrize(
    "points,reason",
    [([[1500, 100], [1700, 140]], "box_outside_image"), ([[500, 100], [500, 140]], "box_zero_area")],
    ids=["outside", "zero-area"],
)
def test_unliftable_truth_box_is_skipped_with_its_reason(sample6_copy, tmp_path, points, reason):
    """A ground-truth box of zero area or outside the image: the frame is ok, that element is unlifted with a reason."""
    frame, info_path = _annotated_with_tes(sample6_copy)[0]
    info = json.loads(info_path.read_text())
    tes = info["annotation"]["traffic_element"]
    tes[0].update(points=points)
    info_path.write_text(json.dumps(info))
    summary, rows = _run(sample6_copy, tmp_path / "o")
    row = rows[frame.key.frame_token]
    assert row["status"] == "ok" and summary.num_errors == 0
    assert [u["te_id"] for u in row["unlifted"]] == [str(tes[0]["id"])] and row["unlifted"][0]["reason"] == reason
    assert sorted(t["te_id"] for t in row["tes"]) == sorted(str(t["id"]) for t in tes[1:])  # the others are lifted


def test_strict_fails_with_exit_code(sample6_copy, tmp_path):
    f = _victim(sample6_copy)
    f.lidar.path.unlink()
    proc = run_cli(
        "run",
        "--dataroot",
        sample6_copy / "nuscenes",
        "--openlanev2",
        sample6_copy / "openlanev2",
        "--out",
        tmp_path / "o",
        "--strict",
        "--require-lidar",
        "--no-progress",
        subprocess=True,  # the exit code of the installed console script, not only of the Typer app
    )
    assert proc.returncode == 5, proc.stderr
    assert f.key.frame_token in proc.stderr and "LiDAR file is missing" in proc.stderr
    proc = run_cli(
        "run",
        "--dataroot",
        sample6_copy / "nuscenes",
        "--openlanev2",
        sample6_copy / "openlanev2",
        "--out",
        tmp_path / "o2",
        "--require-lidar",
        "--no-progress",
    )
    assert proc.returncode == 0 and "errors: 1\n" in proc.stdout


def test_dataroot_that_is_not_nuscenes(tmp_path, sample6):
    (tmp_path / "empty").mkdir()
    proc = run_cli("run", "--dataroot", tmp_path / "empty", "--openlanev2", sample6 / "openlanev2", "--out", tmp_path / "o")
    assert proc.returncode == 3
    assert "not a nuScenes dataroot" in proc.stderr and str(tmp_path / "empty") in proc.stderr
    bad = tmp_path / "bad"
    shutil.copytree(sample6 / "nuscenes", bad)
    (bad / "v1.0-mini" / "ego_pose.json").unlink()
    proc = run_cli("run", "--dataroot", bad, "--openlanev2", sample6 / "openlanev2", "--out", tmp_path / "o")
    assert proc.returncode == 3 and "ego_pose.json is missing" in proc.stderr


def test_bad_config_exit_code(tmp_path, sample6):
    p = tmp_path / "p.yaml"
    p.write_text("fusion: {tolerence_rel: 0.3}\n")
    proc = run_cli(
        "run",
        "--pipeline",
        p,
        "--dataroot",
        sample6 / "nuscenes",
        "--openlanev2",
        sample6 / "openlanev2",
        "--out",
        tmp_path / "o",
    )
    assert proc.returncode == 2 and "tolerence_rel" in proc.stderr
