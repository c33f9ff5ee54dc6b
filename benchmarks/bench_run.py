"""End-to-end benchmark of `te-label run` against a plain sequential loop, and peak memory.

    .venv/bin/python benchmarks/bench_run.py [--frames 300] [--rss-frames 200,2000] [--out bench_out/run]

1. Generates a base sample (nuScenes layout, ~27k-point sweeps) and tiles it into a dataroot of
   N frames (new tokens and poses, the same sensor files) plus a boxes file of its TE boxes.
2. Times a plain sequential loop written here (read the tables, then per frame: check the image,
   read the sweep, project, per box the reference rule, back-project; one Parquet at the end)
   and `te-label lift` with --workers 1 and 2 on the same frames: frames/s and the ratio.
3. Peak RSS of `te-label lift` at each of --rss-frames, to show memory does not grow with the
   dataset. Results are printed and saved as JSON next to the run folders.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
TE_LABEL = Path(sys.executable).parent / "te-label"


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:  # another file system
        shutil.copy2(src, dst)


def tile_dataset(base: Path, dst: Path, frames: int) -> tuple[Path, Path]:
    """A nuScenes dataroot of ``frames`` keyframes reusing ``base``'s files, and its boxes file."""
    from te_label.sample import generate_sample  # noqa: F401  (base is made by the caller)

    src_root = base / "nuscenes"
    version = next(p.name for p in src_root.glob("v1.0-*"))
    tables = {
        n: json.loads((src_root / version / f"{n}.json").read_text())
        for n in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log")
    }
    truth = pq.read_table(base / "truth.parquet").to_pylist()
    boxes_by_token: dict[str, list[dict]] = {}
    for t in truth:
        if t["in_openlanev2"]:
            boxes_by_token.setdefault(t["frame_token"], []).append(t)
    root = dst / "nuscenes"
    if root.exists():
        shutil.rmtree(root)
    (root / version).mkdir(parents=True)
    # hard links, not a symlink to the base's folder: te-label refuses sensor files that resolve outside the dataroot
    shutil.copytree(src_root / "samples", root / "samples", copy_function=_link_or_copy)
    samples = sorted(tables["sample"], key=lambda s: s["timestamp"])
    sd_by_sample: dict[str, list[dict]] = {}
    for sd in tables["sample_data"]:
        sd_by_sample.setdefault(sd["sample_token"], []).append(sd)
    poses = {p["token"]: p for p in tables["ego_pose"]}
    out = {"scene": [], "sample": [], "sample_data": [], "ego_pose": []}
    boxes_rows = []
    per_scene = 40
    for i in range(frames):
        s = samples[i % len(samples)]
        scene_i = i // per_scene
        token = f"{i:032x}"
        if i % per_scene == 0:
            out["scene"].append(
                {
                    "token": f"s{scene_i:031x}",
                    "log_token": tables["log"][0]["token"],
                    "nbr_samples": per_scene,
                    "first_sample_token": token,
                    "last_sample_token": token,
                    "name": f"scene-{scene_i:05d}",
                    "description": "tiled",
                }
            )
        t_us = 1_600_000_000_000_000 + i * 500_000
        out["sample"].append({"token": token, "timestamp": t_us, "prev": "", "next": "", "scene_token": f"s{scene_i:031x}"})
        for j, sd in enumerate(sd_by_sample[s["token"]]):
            pose = dict(
                poses[sd["ego_pose_token"]], token=f"p{i:027x}{j:04x}", timestamp=t_us + (sd["timestamp"] - s["timestamp"])
            )
            out["ego_pose"].append(pose)
            out["sample_data"].append(
                dict(sd, token=f"d{i:027x}{j:04x}", sample_token=token, ego_pose_token=pose["token"], timestamp=pose["timestamp"])
            )
        rows = boxes_by_token.get(s["token"], [])
        if not rows:
            boxes_rows.append({"frame_token": token, "x_min": None, "y_min": None, "x_max": None, "y_max": None})
        for t in rows:
            boxes_rows.append(
                {
                    "frame_token": token,
                    "camera": "CAM_FRONT",
                    "x_min": t["x_min_px"],
                    "y_min": t["y_min_px"],
                    "x_max": t["x_max_px"],
                    "y_max": t["y_max_px"],
                    "class_id": t["class_id"],
                    "te_id": t["te_id"],
                }
            )
    for name in ("calibrated_sensor", "sensor", "log"):
        out[name] = tables[name]
    for name in ("category", "attribute", "visibility", "instance", "sample_annotation", "map"):
        out[name] = []
    for name, rows in out.items():
        (root / version / f"{name}.json").write_text(json.dumps(rows))
    boxes = dst / "boxes.jsonl"
    boxes.write_text("\n".join(json.dumps(r) for r in boxes_rows) + "\n")
    return root, boxes


def plain_loop(dataroot: Path, boxes_path: Path, out: Path) -> int:
    """The obvious sequential implementation of the same job, step by step, box by box."""
    version = next(p.name for p in dataroot.glob("v1.0-*"))
    t = {
        n: json.loads((dataroot / version / f"{n}.json").read_text())
        for n in ("sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor")
    }
    calib = {c["token"]: c for c in t["calibrated_sensor"]}
    chan = {s["token"]: s["channel"] for s in t["sensor"]}
    poses = {p["token"]: p for p in t["ego_pose"]}
    by_sample: dict[str, dict] = {}
    for sd in t["sample_data"]:
        by_sample.setdefault(sd["sample_token"], {})[chan[calib[sd["calibrated_sensor_token"]]["sensor_token"]]] = sd
    boxes: dict[str, list] = {}
    for line in boxes_path.read_text().splitlines():
        r = json.loads(line)
        boxes.setdefault(r["frame_token"], []).append(r)

    def mat(q, tr):
        w, x, y, z = np.asarray(q) / np.linalg.norm(q)
        m = np.eye(4)
        m[:3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
        m[:3, 3] = tr
        return m

    rows = []
    for s in sorted(t["sample"], key=lambda s: s["timestamp"]):
        cam, lid = by_sample[s["token"]]["CAM_FRONT"], by_sample[s["token"]]["LIDAR_TOP"]
        img = dataroot / cam["filename"]
        with Image.open(img) as im:  # the same image check as te-label: header, size, JPEG end marker
            assert im.size == (cam["width"], cam["height"])
        with open(img, "rb") as fh:
            fh.seek(os.path.getsize(img) - 64)
            assert b"\xff\xd9" in fh.read()
        pts = np.fromfile(dataroot / lid["filename"], dtype=np.float32).reshape(-1, 5)
        cc, lc = calib[cam["calibrated_sensor_token"]], calib[lid["calibrated_sensor_token"]]
        K = np.asarray(cc["camera_intrinsic"])
        ego_T_cam = mat(cc["rotation"], cc["translation"])
        world_T_ego_c = mat(poses[cam["ego_pose_token"]]["rotation"], poses[cam["ego_pose_token"]]["translation"])
        world_T_ego_l = mat(poses[lid["ego_pose_token"]]["rotation"], poses[lid["ego_pose_token"]]["translation"])
        cam_T_lidar = np.linalg.inv(world_T_ego_c @ ego_T_cam) @ world_T_ego_l @ mat(lc["rotation"], lc["translation"])
        p = (cam_T_lidar @ np.c_[pts[:, :3], np.ones(len(pts))].T).T[:, :3]
        p = p[p[:, 2] > 1.0]
        uv = (K @ p.T).T
        uv = uv[:, :2] / uv[:, 2:3]
        tes = []
        for b in boxes.get(s["token"], []):
            if b.get("x_min") is None:
                continue
            h, w = b["y_max"] - b["y_min"], b["x_max"] - b["x_min"]
            size = 0.9 if b["class_id"] <= 3 else 0.75
            ref = K[1, 1] * size / h if h >= w else K[0, 0] * size / w
            inside = (uv[:, 0] >= b["x_min"]) & (uv[:, 0] <= b["x_max"]) & (uv[:, 1] >= b["y_min"]) & (uv[:, 1] <= b["y_max"])
            d = p[inside, 2]
            z = ref
            if d.size:
                c = d[np.argmin(np.abs(d - ref))]
                if abs(c - ref) <= max(1.0, 0.2 * ref):
                    z = float(np.median(d[np.abs(d - c) <= 0.5]))
            u, v = (b["x_min"] + b["x_max"]) / 2, (b["y_min"] + b["y_max"]) / 2
            p_cam = z * np.linalg.inv(K) @ [u, v, 1.0]
            p_ego = (ego_T_cam @ np.r_[p_cam, 1.0])[:3]
            tes.append({"te_id": b["te_id"], "class_id": b["class_id"], "depth_m": z, "center_ego_m": p_ego.tolist()})
        rows.append({"frame_token": s["token"], "tes": tes})
    pq.write_table(pa.Table.from_pylist(rows), out)
    return len(rows)


def time_cli(args: list[str]) -> tuple[float, int]:
    """Wall seconds and peak RSS (KiB) of a te-label run in a fresh child process."""
    code = (
        "import resource, subprocess, sys, time; t = time.perf_counter(); "
        "subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL); "
        "print(time.perf_counter() - t, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
    )
    res = subprocess.run([sys.executable, "-c", code, str(TE_LABEL), *args], check=True, capture_output=True, text=True)
    wall, rss = res.stdout.split()
    return float(wall), int(rss)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--rss-frames", default="200,2000")
    ap.add_argument("--out", type=Path, default=REPO / "bench_out" / "run")
    a = ap.parse_args()
    from te_label.sample import generate_sample

    a.out.mkdir(parents=True, exist_ok=True)
    base = a.out / "base"
    if not (base / "truth.parquet").exists():
        generate_sample(base, frames=40, seed=1, frames_per_scene=20, overwrite=True)
    report: dict = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "frames": a.frames,
    }
    root, boxes = tile_dataset(base, a.out / f"tiled{a.frames}", a.frames)
    t0 = time.perf_counter()
    n = plain_loop(root, boxes, a.out / "plain.parquet")
    plain_s = time.perf_counter() - t0
    report["plain_loop"] = {"seconds": round(plain_s, 3), "frames_per_s": round(n / plain_s, 2)}
    print(f"plain sequential loop: {n} frames in {plain_s:.2f} s = {n / plain_s:.1f} frames/s")
    for workers in (1, 2):
        run_dir = a.out / f"te_label_w{workers}"
        wall, rss = time_cli(
            [
                "lift",
                "--dataroot",
                str(root),
                "--boxes",
                str(boxes),
                "--out",
                str(run_dir),
                "--force",
                "--no-progress",
                "--no-aggregate",
                "--frames-per-shard",
                "100",
                "--workers",
                str(workers),
                "--fusion",
                "reference",
            ]
        )  # the plain loop applies the reference rule
        report[f"te_label_workers{workers}"] = {
            "seconds": round(wall, 3),
            "frames_per_s": round(a.frames / wall, 2),
            "ratio_vs_plain": round(plain_s / wall, 3),
            "peak_rss_mib": round(rss / 1024, 1),
        }
        print(
            f"te-label lift --workers {workers}: {wall:.2f} s = {a.frames / wall:.1f} frames/s, "
            f"{plain_s / wall:.2f}x the plain loop (process start and imports included)"
        )
    rss_report = {}
    for n_frames in (int(x) for x in a.rss_frames.split(",")):
        root_n, boxes_n = tile_dataset(base, a.out / f"tiled{n_frames}", n_frames)
        wall, rss = time_cli(
            [
                "lift",
                "--dataroot",
                str(root_n),
                "--boxes",
                str(boxes_n),
                "--out",
                str(a.out / f"rss{n_frames}"),
                "--force",
                "--no-progress",
                "--no-aggregate",
                "--frames-per-shard",
                "100",
            ]
        )
        rss_report[n_frames] = {"peak_rss_mib": round(rss / 1024, 1), "seconds": round(wall, 2)}
        print(f"peak RSS at {n_frames} frames: {rss / 1024:.0f} MiB ({wall:.1f} s)")
    sizes = sorted(rss_report)
    report["peak_rss"] = rss_report
    if len(sizes) >= 2:
        growth = rss_report[sizes[-1]]["peak_rss_mib"] / rss_report[sizes[0]]["peak_rss_mib"] - 1
        report["rss_growth"] = round(growth, 4)
        print(f"peak RSS growth {sizes[0]} -> {sizes[-1]} frames: {100 * growth:+.1f}%")
    (a.out / "bench_run.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"saved {a.out / 'bench_run.json'}")


if __name__ == "__main__":
    main()
