"""Reliability: the run folder never loses finished labels nor keeps stale ones (issue 19; `make test-reliability`).

Each test replays one case of the probe on the generated sample: a rerun over another selection or
dataroot, changed inputs, a concurrent run, a corrupted or deleted table, a full disk, and bad values
in the dataset; each counts the frames kept, flagged and lost (lost is always 0).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import TE_LABEL, run_cli, sample_config, shard_tables

from te_label.foundation.errors import OutputError
from te_label.io.shards.reader import shard_files
from te_label.pipeline.folder_guard import LOCK_FILE, RunLock
from te_label.runs.job import run_job

QUIET = {"log": lambda m: None}


def _cfg(sample, out, **over):
    over.setdefault("aggregate", False)
    return sample_config(sample, out, frames_per_shard=3, **over)


def _counts(out: Path, planned: int) -> dict:
    """Frames kept (ok / no annotation), flagged (error rows) and lost (planned, in no row) of a run folder."""
    rows = [r for f in shard_files(out) for r in pq.read_table(f, columns=["frame_token", "status"]).to_pylist()]
    tokens = [r["frame_token"] for r in rows]
    assert len(tokens) == len(set(tokens)), "a frame is in the folder twice"
    flagged = sum(r["status"] == "error" for r in rows)
    return {"kept": len(rows) - flagged, "flagged": flagged, "lost": planned - len(rows)}


@pytest.fixture
def sample(sample20, tmp_path) -> Path:
    dst = tmp_path / "sample"
    shutil.copytree(sample20, dst)
    return dst


def _mtimes(out: Path) -> dict:
    return {f.name: f.stat().st_mtime_ns for f in shard_files(out)}


# -- item 1: a rerun over another selection or dataroot deletes nothing --------------------------
def test_rerun_with_limit_or_other_dataroot_deletes_nothing(sample, tmp_path):
    out = tmp_path / "run"
    run_job(_cfg(sample, out), **QUIET)
    before = shard_tables(out)
    with pytest.raises(OutputError, match="does not plan.*Nothing was deleted.*--prune"):
        run_job(_cfg(sample, out, limit=4), **QUIET)
    assert shard_tables(out).keys() == before.keys()
    from te_label.sample import generate_sample

    generate_sample(tmp_path / "other", frames=20, seed=7)  # another dataset: other frames
    with pytest.raises(OutputError, match="inputs changed.*dataroot: frames:"):
        run_job(_cfg(tmp_path / "other", out), **QUIET)
    assert shard_tables(out).keys() == before.keys()
    moved = tmp_path / "moved"
    shutil.move(sample, moved)  # the same dataset, elsewhere: resumes
    assert run_job(_cfg(moved, out), **QUIET).frames_labelled == 0
    shutil.move(moved, sample)
    assert _counts(out, 20) == {"kept": 20, "flagged": 0, "lost": 0}
    # the same command as before still resumes; --prune removes only what the selection leaves out
    assert run_job(_cfg(sample, out), **QUIET).frames_labelled == 0
    run_job(_cfg(sample, out, limit=4, prune=True), **QUIET)
    assert _counts(out, 4) == {"kept": 4, "flagged": 0, "lost": 0}


def test_cli_limit_rerun_is_refused_with_the_reason(sample, tmp_path):
    out = tmp_path / "run"
    args = ["run", "--dataroot", sample / "nuscenes", "--openlanev2", sample / "openlanev2", "--out", out]
    args += ["--frames-per-shard", "3", "--no-progress", "--no-aggregate"]
    run_cli(*args, check=True)
    n = len(shard_files(out))
    proc = run_cli(*args, "--limit", "4")
    assert proc.returncode == 6 and "Nothing was deleted" in proc.stderr and "--prune" in proc.stderr
    assert len(shard_files(out)) == n == 7


# -- item 2: the run's identity covers its inputs; --retry-errors -------------------------------
def test_changed_box_annotations_are_refused_not_kept_stale(sample, tmp_path):
    out = tmp_path / "run"
    run_job(_cfg(sample, out), **QUIET)
    info = sorted((sample / "openlanev2").rglob("info/*.json"))[0]
    doc = json.loads(info.read_text())
    info.write_text(json.dumps(doc) + "\n")  # corrected (rewritten) annotation
    with pytest.raises(OutputError, match="inputs changed.*openlanev2"):
        run_job(_cfg(sample, out), **QUIET)
    assert run_job(_cfg(sample, out, force=True), **QUIET).frames_labelled == 20


def test_changed_model_weights_are_refused_naming_them(sample, tmp_path):
    """A local weights file is identified by its content: retrained weights under the same name are a new input.
    (The size-prior backend does not read ``depth.model``; the run's identity records it all the same.)"""
    weights = tmp_path / "depth.pt"
    weights.write_bytes(b"weights v1")
    out = tmp_path / "run"
    run_job(_cfg(sample, out, depth={"model": str(weights)}), **QUIET)
    assert run_job(_cfg(sample, out, depth={"model": str(weights)}), **QUIET).frames_labelled == 0  # unchanged: resumes
    weights.write_bytes(b"weights v2")  # retrained, same path
    with pytest.raises(OutputError, match=r"inputs changed.*depth\.model: sha256:"):
        run_job(_cfg(sample, out, depth={"model": str(weights)}), **QUIET)
    assert _counts(out, 20) == {"kept": 20, "flagged": 0, "lost": 0}


def test_a_corrected_boxes_file_is_refused_not_kept_stale(sample, tmp_path):
    frames = sorted(_keyframe_rows(sample))
    boxes = tmp_path / "boxes.jsonl"
    row = {"camera": "CAM_FRONT", "x_min": 100.0, "y_min": 100.0, "x_max": 120.0, "y_max": 140.0, "class_id": 1, "score": 0.9}
    boxes.write_text("".join(json.dumps({"frame_token": t, **row}) + "\n" for t in frames))
    out = tmp_path / "run"
    run_job(_cfg(sample, out, boxes=str(boxes), box_source="boxes", openlanev2=None), **QUIET)
    boxes.write_text("".join(json.dumps({"frame_token": t, **row, "x_max": 125.0}) + "\n" for t in frames))  # corrected
    with pytest.raises(OutputError, match=r"inputs changed.*boxes: sha256:"):
        run_job(_cfg(sample, out, boxes=str(boxes), box_source="boxes", openlanev2=None), **QUIET)
    assert _counts(out, 20) == {"kept": 20, "flagged": 0, "lost": 0}

    other = tmp_path / "copy"
    shutil.copytree(sample, other)
    assert _cfg(sample, tmp_path / "a").config_hash() == _cfg(other, tmp_path / "b").config_hash()


def _rows_rewritten(before: dict, after: dict) -> list[tuple[dict, dict]]:
    """The (old, new) rows that changed, checking that one shard only was rewritten, same frames in it."""
    changed = [n for n in after if not after[n].equals(before[n])]
    assert len(changed) == 1  # only the unit holding the repaired frame was rewritten
    old_rows, new_rows = before[changed[0]].to_pylist(), after[changed[0]].to_pylist()
    assert [r["frame_token"] for r in old_rows] == [r["frame_token"] for r in new_rows]
    return [(o, n) for o, n in zip(old_rows, new_rows) if o != n]


def test_retry_errors_relabels_only_the_error_frames(sample, tmp_path):
    out = tmp_path / "run"
    images = sorted((sample / "nuscenes" / "samples" / "CAM_FRONT").glob("*.jpg"))
    victim = images[4]
    good = victim.read_bytes()
    victim.write_bytes(good[: len(good) // 3])  # cut to a third
    run_job(_cfg(sample, out), **QUIET)
    assert _counts(out, 20) == {"kept": 19, "flagged": 1, "lost": 0}
    before = shard_tables(out)
    victim.write_bytes(good)  # repaired
    assert run_job(_cfg(sample, out), **QUIET).frames_labelled == 0  # a plain rerun keeps the error row
    summary = run_job(_cfg(sample, out, retry_errors=True), **QUIET)
    assert summary.frames_labelled == 1
    assert _counts(out, 20) == {"kept": 20, "flagged": 0, "lost": 0}
    assert len(_rows_rewritten(before, shard_tables(out))) == 1


@pytest.mark.slow  # starts a Ray cluster
def test_retry_errors_with_the_ray_executor_relabels_only_the_error_frame(sample, tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is an optional extra (te-label[ray])")
    out = tmp_path / "run"
    images = sorted((sample / "nuscenes" / "samples" / "CAM_FRONT").glob("*.jpg"))
    victim = images[7]
    good = victim.read_bytes()
    victim.write_bytes(good[: len(good) // 2])  # cut in half
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        run_job(_cfg(sample, out, executor="ray", workers=2), **QUIET)
        assert _counts(out, 20) == {"kept": 19, "flagged": 1, "lost": 0}
        before = shard_tables(out)
        bad = [r for t in before.values() for r in t.to_pylist() if r["status"] == "error"]
        assert len(bad) == 1 and str(victim) in bad[0]["error"], bad
        victim.write_bytes(good)  # repaired
        summary = run_job(_cfg(sample, out, executor="ray", workers=2, retry_errors=True), **QUIET)
    finally:
        ray.shutdown()
    assert summary.frames_labelled == 1
    assert _counts(out, 20) == {"kept": 20, "flagged": 0, "lost": 0}
    diff = _rows_rewritten(before, shard_tables(out))
    assert len(diff) == 1 and diff[0][0]["frame_token"] == bad[0]["frame_token"] and diff[0][1]["status"] == "ok"


# -- item 3: one run at a time -------------------------------------------------------------------
def test_a_second_run_on_a_locked_folder_is_refused(sample, tmp_path):
    out = tmp_path / "run"
    holder = RunLock(out)
    holder.acquire(False, "x", lambda: None)
    holder.prepared()  # a run past its folder check, labelling
    try:
        with pytest.raises(OutputError, match="in use by another te-label run"):
            run_job(_cfg(sample, out), **QUIET)
        with pytest.raises(OutputError, match="in use"):
            run_job(_cfg(sample, out, fusion={"tolerance_rel": 0.5}, shard="0/2"), **QUIET)
    finally:
        holder.release()
    assert not shard_files(out)
    assert run_job(_cfg(sample, out), **QUIET).frames_labelled == 20


def test_two_concurrent_runs_of_different_configurations(sample, tmp_path):
    out = tmp_path / "run"
    base = ["run", "--dataroot", sample / "nuscenes", "--openlanev2", sample / "openlanev2", "--out", out]
    base += ["--frames-per-shard", "1", "--no-progress", "--no-aggregate"]
    env = dict(os.environ)
    procs = [
        subprocess.Popen(
            [str(TE_LABEL), *map(str, base), *extra], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env
        )
        for extra in ([], ["--fusion", "lidar-median"])
    ]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes[0] == 0 and codes[1] == 6, results  # one labels, the other is refused (in use / other config)
    hashes = {pq.read_schema(f).metadata[b"te_label.config_hash"] for f in shard_files(out)}
    assert len(hashes) == 1
    assert _counts(out, 20) == {"kept": 20, "flagged": 0, "lost": 0}
    assert (out / LOCK_FILE).exists()


# -- items 6 and 11: resume verifies every table it skips ----------------------------------------
def _garble_pages(path: Path) -> None:
    data = bytearray(path.read_bytes())
    footer_len = int.from_bytes(data[-8:-4], "little")
    lo, hi = 4, len(data) - 8 - footer_len
    for i in range(lo + (hi - lo) // 4, lo + 3 * (hi - lo) // 4):
        data[i] ^= 0x5A
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["garbled", "truncated", "deleted-side-table", "truncated-side-table"])
def test_resume_relabels_only_the_damaged_unit(sample, tmp_path, damage):
    out = tmp_path / "run"
    cfg = _cfg(sample, out, stages=("lift", "topo"), topo={"encoder": "none"})
    run_job(cfg, **QUIET)
    names = sorted(_mtimes(out))
    victim = names[2]
    side = out / "topology" / victim
    assert side.is_file()
    if damage == "garbled":
        _garble_pages(out / "shards" / victim)
    elif damage == "truncated":
        p = out / "shards" / victim
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    elif damage == "deleted-side-table":
        side.unlink()
    else:
        side.write_bytes(side.read_bytes()[:100])
    before = _mtimes(out)
    logs: list[str] = []
    summary = run_job(cfg, log=logs.append)
    assert summary.shards_written == 1 and summary.frames_labelled == 3
    assert any("resume check" in m and victim in m for m in logs), logs
    after = _mtimes(out)
    assert [n for n in names if after[n] != before.get(n)] == [victim]
    assert pq.read_table(side).num_rows == 3
    assert _counts(out, 20) == {"kept": 20, "flagged": 0, "lost": 0}


# -- item 10: a full disk ----------------------------------------------------------------------
def test_disk_full_names_the_path_exits_7_and_leaves_no_temp_file(sample, tmp_path):
    if os.geteuid() != 0:
        pytest.skip("needs root to mount a small tmpfs (a real full disk; a mock would not show the OS's errors)")
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=48k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("mount -t tmpfs failed (no CAP_SYS_ADMIN in this container)")
    try:
        out = mnt / "run"
        args = ["run", "--dataroot", sample / "nuscenes", "--openlanev2", sample / "openlanev2", "--out", out]
        proc = run_cli(*args, "--frames-per-shard", "3", "--no-progress", "--no-aggregate")
        assert proc.returncode == 7, proc.stderr
        assert "No space left on device" in proc.stderr and str(out) in proc.stderr
        assert "Traceback" not in proc.stderr
        assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
        kept = len(shard_files(out))
        assert all(pq.read_table(f).num_rows == 3 for f in shard_files(out))  # what was written is whole
    finally:
        subprocess.run(["umount", str(mnt)], check=False)
    assert kept < 7


# -- items 4, 5, 7, 8, 12, 13: every bad value isolated to its frame -----------------------------
def _tables(sample: Path) -> Path:
    return sample / "nuscenes" / "v1.0-mini"


def _load(sample: Path, name: str) -> list:
    return json.loads((_tables(sample) / f"{name}.json").read_text())


def _save(sample: Path, name: str, rows: list) -> Path:
    path = _tables(sample) / f"{name}.json"
    path.write_text(json.dumps(rows))
    return path


def _keyframe_rows(sample: Path) -> dict:
    """sample token -> {"cam": sample_data row of CAM_FRONT, "lidar": of LIDAR_TOP} (indices into sample_data)."""
    out: dict = {}
    for i, sd in enumerate(_load(sample, "sample_data")):
        kind = "cam" if "/CAM_FRONT/" in sd["filename"] else "lidar" if "/LIDAR_TOP/" in sd["filename"] else None
        if kind and sd["is_key_frame"]:
            out.setdefault(sd["sample_token"], {})[kind] = i
    return out


def _rows(out: Path) -> dict:
    return {r["frame_token"]: r for f in shard_files(out) for r in pq.read_table(f).to_pylist()}


@pytest.mark.parametrize("table", ["sample", "calibrated_sensor", "ego_pose"])
def test_duplicate_tokens_are_dataset_errors(sample, tmp_path, table):
    rows = _load(sample, table)
    dup = dict(rows[1])
    rows.append(dup)
    path = _save(sample, table, rows)
    args = ["run", "--dataroot", sample / "nuscenes", "--openlanev2", sample / "openlanev2", "--out", tmp_path / "o"]
    proc = run_cli(*args, "--no-progress")
    assert proc.returncode == 3, proc.stderr
    assert str(path) in proc.stderr and dup["token"] in proc.stderr and "more than once" in proc.stderr


def test_missing_or_empty_lidar_is_flagged_and_counted(sample, tmp_path):
    frames = _keyframe_rows(sample)
    tokens = sorted(frames)
    sd = _load(sample, "sample_data")
    missing, empty, dangling = tokens[2], tokens[5], tokens[8]
    (sample / "nuscenes" / sd[frames[empty]["lidar"]]["filename"]).write_bytes(b"")
    sd[frames[dangling]["lidar"]]["calibrated_sensor_token"] = "0" * 32  # its calibration does not exist
    drop = frames[missing]["lidar"]
    _save(sample, "sample_data", [r for i, r in enumerate(sd) if i != drop])
    out = tmp_path / "run"
    summary = run_job(_cfg(sample, out), **QUIET)
    rows = _rows(out)
    assert rows[missing]["lidar_status"] == rows[dangling]["lidar_status"] == "missing"
    assert rows[empty]["lidar_status"] == "empty"
    others = [r for t, r in rows.items() if t not in (missing, empty, dangling)]
    labelled = [r for r in others if r["status"] == "ok"]  # no_annotation frames never read their sweep
    assert labelled and all(r["lidar_status"] == "ok" for r in labelled)
    assert all(r["lidar_status"] is None for r in others if r["status"] != "ok")
    assert summary.totals.as_dict()["lidar_status"] == {"ok": len(labelled), "missing": 2, "empty": 1}
    assert _counts(out, 20) == {"kept": 20, "flagged": 0, "lost": 0}


def _mutate(sample: Path, frame: str, frames: dict, how: str) -> tuple[str, ...]:
    """Break one value of ``frame``; returns what its error must name."""
    sd = _load(sample, "sample_data")
    cam = sd[frames[frame]["cam"]]
    if how in ("quaternion-0.05", "intrinsic-text"):
        cs = _load(sample, "calibrated_sensor")
        calib = dict(next(c for c in cs if c["token"] == cam["calibrated_sensor_token"]))
        calib["token"] = ("c" if how == "quaternion-0.05" else "d") * 32
        if how == "quaternion-0.05":
            calib["rotation"] = [0.05 * x for x in calib["rotation"]]
        else:
            calib["camera_intrinsic"] = "fx=1266 fy=1266"
        cam["calibrated_sensor_token"] = calib["token"]
        _save(sample, "calibrated_sensor", [*cs, calib])
        _save(sample, "sample_data", sd)
        return ("calibrated_sensor.json", "calibrated_sensor " + calib["token"])
    if how == "no-width":
        del cam["width"]
        _save(sample, "sample_data", sd)
        return ("sample_data.json", "width")
    if how == "pose-text":
        poses = _load(sample, "ego_pose")
        pose = dict(next(p for p in poses if p["token"] == cam["ego_pose_token"]))
        pose["token"] = "e" * 32
        pose["rotation"] = "identity"
        cam["ego_pose_token"] = pose["token"]
        _save(sample, "ego_pose", [*poses, pose])
        _save(sample, "sample_data", sd)
        return ("ego_pose.json", "rotation")
    if how == "path-escape":
        cam["filename"] = "../../etc/passwd"
        _save(sample, "sample_data", sd)
        return ("outside the dataroot",)
    if how == "path-absolute":  # an absolute path is refused even where it names a file inside the dataroot
        cam["filename"] = str((sample / "nuscenes" / cam["filename"]).resolve())
        _save(sample, "sample_data", sd)
        return ("outside the dataroot", cam["filename"])
    if how == "symlink-out":  # a link inside the dataroot to an image outside it
        outside = sample.parent / "outside.jpg"
        shutil.copy(sample / "nuscenes" / cam["filename"], outside)
        link = Path(cam["filename"]).with_name("link-out.jpg").as_posix()
        (sample / "nuscenes" / link).symlink_to(outside)
        cam["filename"] = link
        _save(sample, "sample_data", sd)
        return ("outside the dataroot", link)
    if how == "fifo-sweep":
        lidar = sample / "nuscenes" / sd[frames[frame]["lidar"]]["filename"]
        lidar.unlink()
        os.mkfifo(lidar)
        return ("not a regular file", str(lidar))
    image = sample / "nuscenes" / cam["filename"]
    if how == "fifo-image":
        image.unlink()
        os.mkfifo(image)
        return ("not a regular file", str(image))
    if how == "jpeg-garbled":
        # 1 KiB of garbage in the scan data, with a stray start-of-image marker in it: the structure walk must
        # name it without a decode. Garbage bytes alone (os.urandom, as this was) left the file's structure
        # intact in ~2% of runs (no 0xFF among 1,024 bytes: (255/256)^1024), which only a decode
        # (--strict-images) can tell, and the test failed at random
        data = bytearray(image.read_bytes())
        n = len(data)
        garbage = np.random.default_rng(19).integers(0, 256, 1024, dtype=np.uint8)
        garbage[512:514] = (0xFF, 0xD8)
        data[n // 2 : n // 2 + 1024] = garbage.tobytes()
        image.write_bytes(bytes(data))
        return ("cannot be decoded", str(image))
    if how == "huge-sweep":
        lidar = sample / "nuscenes" / sd[frames[frame]["lidar"]]["filename"]
        with lidar.open("r+b") as fh:
            fh.truncate(600 << 20)  # sparse: 600 MiB on paper, nothing on disk
        return ("MiB limit", str(lidar))
    raise AssertionError(how)


PROBE = ["quaternion-0.05", "intrinsic-text", "no-width", "pose-text", "path-escape", "fifo-image", "jpeg-garbled", "huge-sweep",
         "fifo-sweep", "path-absolute"]  # fmt: skip


@pytest.mark.parametrize("how", ["symlink-out"])
def test_a_nuscenes_path_through_a_symlink_out_of_the_dataroot_is_its_frames_error(sample, tmp_path, how):
    frames = _keyframe_rows(sample)
    token = sorted(frames)[3]
    needles = _mutate(sample, token, frames, how)
    out = tmp_path / "run"
    run_job(_cfg(sample, out), **QUIET)
    r = _rows(out)[token]
    assert r["status"] == "error" and token in r["error"] and all(n in r["error"] for n in needles), r
    assert _counts(out, 20) == {"kept": 19, "flagged": 1, "lost": 0}


def test_probe_bad_values_each_become_their_frames_error(sample, tmp_path):
    """The probe's bad values, one per frame, in one run: each is its frame's error; nothing else is touched."""
    frames = _keyframe_rows(sample)
    tokens = sorted(frames)
    expected = {tokens[2 * i]: (how, _mutate(sample, tokens[2 * i], frames, how)) for i, how in enumerate(PROBE)}
    out = tmp_path / "run"
    logs: list[str] = []
    summary = run_job(_cfg(sample, out, retries=2), log=logs.append)
    rows = _rows(out)
    for token, (how, needles) in expected.items():
        r = rows[token]
        assert r["status"] == "error", (how, r)
        assert token in r["error"], (how, r["error"])
        for n in needles:
            assert n in r["error"], (how, n, r["error"])
    assert not summary.failed_units and not any("retrying" in m for m in logs)
    counts = _counts(out, 20)
    assert counts == {"kept": 20 - len(PROBE), "flagged": len(PROBE), "lost": 0}, counts


def test_sample_without_timestamp_is_a_clear_dataset_error(sample, tmp_path):
    rows = _load(sample, "sample")
    del rows[3]["timestamp"]
    path = _save(sample, "sample", rows)
    proc = run_cli("run", "--dataroot", sample / "nuscenes", "--openlanev2", sample / "openlanev2", "--out", tmp_path / "o")
    assert proc.returncode == 3 and "Traceback" not in proc.stderr
    assert str(path) in proc.stderr and rows[3]["token"] in proc.stderr and "timestamp" in proc.stderr


@pytest.mark.parametrize(
    "field,value,needle", [("score", float("nan"), "score"), ("x_min", True, "x_min"), ("score", "high", "score")]
)
def test_boxes_file_values_are_not_coerced(sample, tmp_path, field, value, needle):
    frames = _keyframe_rows(sample)
    tokens = sorted(frames)
    boxes = tmp_path / "boxes.jsonl"
    lines = [
        {"frame_token": t, "camera": "CAM_FRONT", "x_min": 100.0, "y_min": 100.0, "x_max": 120.0, "y_max": 140.0,
         "class_id": 1, "score": 0.9}
        for t in tokens
    ]  # fmt: skip
    lines[4][field] = value
    boxes.write_text("".join(json.dumps(r) + "\n" for r in lines))
    out = tmp_path / "run"
    run_job(_cfg(sample, out, boxes=str(boxes), box_source="boxes", openlanev2=None), **QUIET)
    rows = _rows(out)
    bad = rows[tokens[4]]
    assert bad["status"] == "error" and needle in bad["error"] and str(boxes.resolve()) in bad["error"], bad
    assert _counts(out, 20) == {"kept": 19, "flagged": 1, "lost": 0}


def test_png_cut_to_a_third_fails_the_image_check(tmp_path):
    import numpy as np
    from PIL import Image

    from te_label.foundation.errors import FrameError
    from te_label.foundation.geometry import SE3, PinholeCamera
    from te_label.foundation.records import CameraView
    from te_label.io.datasets.images import check_image

    path = tmp_path / "cam.png"
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (90, 160, 3), dtype=np.uint8)).save(path)
    K = np.array([[100.0, 0, 80], [0, 100.0, 45], [0, 0, 1]])
    view = CameraView(PinholeCamera.from_K("CAM", K, 160, 90, SE3.identity()), path, "cam.png", 0, SE3.identity())
    check_image(view, "f0", decode=True)  # whole: passes
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    # the header alone still parses; the structural check (the default) sees the cut chunk, as the decode does
    for decode in (False, True):
        with pytest.raises(FrameError, match="cannot be decoded"):
            check_image(view, "f0", decode=decode)


def test_inspect_names_a_garbled_shard_instead_of_a_raw_pyarrow_error(sample, tmp_path):
    out = tmp_path / "run"
    run_job(_cfg(sample, out), **QUIET)
    victim = shard_files(out)[1]
    _garble_pages(victim)
    proc = run_cli("inspect", out)
    assert proc.returncode == 6 and str(victim) in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_a_failing_post_pass_is_recorded_in_run_json_not_a_traceback(sample, tmp_path, monkeypatch):
    from te_label.runs import job

    def out_of_memory(run_dir, **_):
        raise MemoryError("Unable to allocate 931. GiB")

    monkeypatch.setattr(job, "aggregate_run", out_of_memory)
    out = tmp_path / "run"
    with pytest.raises(Exception, match="aggregate failed: MemoryError") as info:
        job.run_job(_cfg(sample, out, aggregate=True), **QUIET)
    assert getattr(info.value, "exit_code", None) == 1
    summary = json.loads((out / "run.json").read_text())
    assert "MemoryError" in summary["aggregate"]["failed"]
    assert _counts(out, 20) == {"kept": 20, "flagged": 0, "lost": 0}


def test_a_flipped_byte_in_a_page_is_caught_by_its_checksum(sample, tmp_path):
    from te_label.pipeline.folder_guard import table_problem

    out = tmp_path / "run"
    run_job(_cfg(sample, out), **QUIET)
    f = shard_files(out)[0]
    assert table_problem(f, 3) is None
    # a byte of page data: the last bytes of the largest column chunk are its last page's body (the file's
    # middle may be the footer, whose statistics Parquet does not checksum; with pyarrow 27 the footer is 3/4 of it)
    md = pq.ParquetFile(f).metadata
    chunks = [md.row_group(0).column(j) for j in range(md.num_columns)]
    c = max(chunks, key=lambda c: c.total_compressed_size)
    start = c.dictionary_page_offset if c.has_dictionary_page else c.data_page_offset
    data = bytearray(f.read_bytes())
    data[start + c.total_compressed_size - 2] ^= 0x01
    f.write_bytes(bytes(data))
    assert table_problem(f, 3) is not None


def test_aggregate_is_refused_while_a_run_labels_the_folder(sample, tmp_path):
    out = tmp_path / "run"
    run_job(_cfg(sample, out), **QUIET)
    holder = RunLock(out)
    holder.acquire(False, "x", lambda: None)
    holder.prepared()
    try:
        proc = run_cli("aggregate", out)
        assert proc.returncode == 6 and "in use by another te-label run" in proc.stderr, proc.stderr
    finally:
        holder.release()
    assert run_cli("aggregate", out).returncode == 0
