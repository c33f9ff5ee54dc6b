"""End-to-end benchmark of `te-label run` against a plain sequential loop, and peak memory.

    .venv/bin/python benchmarks/bench_run.py [--frames 300] [--rss-frames 200,2000] [--repeat 3]
        [--image-check decode|header|both] [--out bench_out/run]

1. Generates a base sample (nuScenes layout, ~27k-point sweeps) and tiles it into a dataroot of
   N frames (new tokens and poses, the same sensor files, hard-linked) plus a boxes file of its TE boxes.
2. Times a plain sequential loop written here (read the tables, then per frame: check the image,
   read the sweep, project, per box the reference rule, back-project; one Parquet at the end)
   and `te-label lift` with --workers 1 and 2 on the same frames, in --repeat alternated rounds
   (the best of each kept, so that a busy machine skews all alike): wall seconds, CPU seconds
   (user + system of every process of the run), frames/s, frames per CPU-second and the ratios.
   Twice: with the image check that decodes the image (te-label with --strict-images, the plain
   loop decodes too) and without a decode (te-label as shipped: the header and a walk of the JPEG's
   structure; the plain loop: the header and the JPEG end marker).
3. Peak RSS of `te-label lift` at each of --rss-frames, to show memory does not grow with the
   dataset. Results are printed and saved as JSON next to the run folders.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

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


def plain_loop(dataroot: Path, boxes_path: Path, out: Path, decode: bool = True) -> int:
    """The obvious sequential implementation of the same job, step by step, box by box.

    ``decode``: the image check decodes the image (1/8 draft, as te-label's check does), else only
    its header and JPEG end marker are read.
    """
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
        with open(img, "rb") as fh:  # the same image check as te-label: header, size, JPEG end marker (and pixels)
            data = fh.read()
        with Image.open(io.BytesIO(data)) as im:
            assert im.size == (cam["width"], cam["height"])
            if decode:
                im.draft("RGB", (im.size[0] // 8, im.size[1] // 8))
                im.load()
        assert b"\xff\xd9" in data[-64:]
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


CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _cpu_of(pid: int) -> Optional[float]:
    """User + system CPU seconds of a live process so far (Linux /proc), None when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime (fields 14 and 15 of stat)


def _children_of(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def time_cli(args: list[str], tree: Optional[Path] = None) -> dict:
    """One te-label run in a child process: wall seconds, CPU seconds (user + system of it and its workers),
    peak RSS (KiB), and the CPU seconds of the parent and of each worker process (sampled from /proc every
    50 ms: a worker's last <50 ms may be missed), which show what runs serially."""
    cmd = [str(TE_LABEL)]
    env = None if tree is None else {**os.environ, "PYTHONPATH": str(tree)}  # another checkout's te_label
    t0 = time.perf_counter()
    with tempfile.TemporaryFile() as err:
        # cwd: `python -c` puts the working folder first on sys.path, which must not be another checkout
        proc = subprocess.Popen([*cmd, *args], stdout=subprocess.DEVNULL, stderr=err, env=env, cwd=tree or REPO)
        workers: dict[int, float] = {}
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)  # reaps it with its rusage (workers included)
            if pid:
                break
            for child in _children_of(proc.pid):
                c = _cpu_of(child)
                if c is not None:
                    workers[child] = max(workers.get(child, 0.0), c)
            time.sleep(0.05)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode:
            err.seek(0)
            raise RuntimeError(f"te-label failed ({proc.returncode}): {err.read().decode()[-2000:]}")
    cpu = usage.ru_utime + usage.ru_stime
    per_worker = sorted(workers.values(), reverse=True)
    return {"wall": wall, "cpu": cpu, "rss": usage.ru_maxrss, "parent_cpu": cpu - sum(per_worker), "worker_cpu": per_worker}


def lift_args(root: Path, boxes: Path, out: Path, workers: int, fusion: Optional[str] = "reference") -> list[str]:
    args = ["lift", "--dataroot", str(root), "--boxes", str(boxes), "--out", str(out), "--force", "--no-progress"]
    args += ["--no-aggregate", "--frames-per-shard", "100", "--workers", str(workers)]
    return args + (["--fusion", fusion] if fusion else [])


def load_average() -> Optional[float]:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--rss-frames", default="200,2000")
    ap.add_argument(
        "--repeat", type=int, default=3, help="rounds of (plain, workers 1, workers 2), alternated; the best of each is kept"
    )
    ap.add_argument(
        "--image-check",
        choices=("decode", "header", "both"),
        default="both",
        help="decode: te-label --strict-images (its image check decodes the image) against a plain loop that decodes "
        "too; header: te-label as shipped (header and JPEG structure, no decode) against a plain loop reading the "
        "header and JPEG end marker; both: each",
    )
    ap.add_argument(
        "--baseline",
        type=Path,
        help="another checkout of te-label (e.g. the previous commit) timed in the same rounds: before/after in one run",
    )
    ap.add_argument("--out", type=Path, default=REPO / "bench_out" / "run")
    a = ap.parse_args()
    a.out = a.out.resolve()  # the te-label runs start in the checkout they time
    from te_label.sample import generate_sample

    a.out.mkdir(parents=True, exist_ok=True)
    base = a.out / "base"
    if not (base / "truth.parquet").exists():
        # the easy sample, pinned: docs/benchmarks.md's throughput and memory figures were measured on
        # it, and a benchmark compares versions on the same input (the realistic default adds walls,
        # occluders and other LiDAR surfaces, which changes the per-frame work)
        generate_sample(base, frames=40, seed=1, frames_per_scene=20, overwrite=True, realism="easy")
    report: dict = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "frames": a.frames,
        "repeat": a.repeat,
        "load_average_start": load_average(),
        "note": "best of --repeat alternated rounds; cpu_s: user + system seconds of all processes of the run "
        "(te-label: its workers included); frames_per_cpu_s = frames / cpu_s",
    }
    root, boxes = tile_dataset(base, a.out / f"tiled{a.frames}", a.frames)
    variants = ("decode", "header") if a.image_check == "both" else (a.image_check,)
    for variant in variants:
        best: dict[str, dict] = {}
        loads = []
        names = ["plain_loop"]
        for _ in range(a.repeat):
            loads.append(load_average())
            c0, t0 = time.process_time(), time.perf_counter()
            n = plain_loop(root, boxes, a.out / "plain.parquet", decode=variant == "decode")
            runs = {"plain_loop": {"wall": time.perf_counter() - t0, "cpu": time.process_time() - c0}}
            trees = {"te_label": None, **({"baseline": a.baseline} if a.baseline else {})}
            for label, tree in trees.items():
                for workers in (1, 2):  # the plain loop applies the reference rule
                    args = lift_args(root, boxes, a.out / f"{label}_w{workers}", workers)
                    if variant == "decode":
                        args.append("--strict-images")  # te-label decodes every image too (1/8 draft)
                    runs[f"{label}_workers{workers}"] = time_cli(args, tree)
            names = list(runs)
            for name, r in runs.items():
                b = best.setdefault(name, {"seconds": r["wall"], "cpu_s": r["cpu"]})
                b["seconds"], b["cpu_s"] = min(b["seconds"], r["wall"]), min(b["cpu_s"], r["cpu"])
                if "parent_cpu" in r and r["cpu"] <= b["cpu_s"]:  # the split of the run with the least CPU
                    b["parent_cpu_s"] = round(r["parent_cpu"], 3)
                    b["worker_cpu_s"] = [round(x, 3) for x in r["worker_cpu"]]
        plain_s = best["plain_loop"]["seconds"]
        for b in best.values():
            b["frames_per_s"] = round(n / b["seconds"], 2)
            b["frames_per_cpu_s"] = round(n / b["cpu_s"], 2)
            b["ratio_vs_plain"] = round(plain_s / b["seconds"], 3)
            b["cpu_ratio_vs_plain"] = round(best["plain_loop"]["cpu_s"] / b["cpu_s"], 3)
            b["seconds"], b["cpu_s"] = round(b["seconds"], 3), round(b["cpu_s"], 3)
            if b.get("worker_cpu_s"):
                # on two free cores a run takes at least its serial part (the parent) plus its busiest worker
                b["critical_path_cpu_s"] = round(b["parent_cpu_s"] + b["worker_cpu_s"][0], 3)
        for label in ("te_label", "baseline"):
            w1, w2 = best.get(f"{label}_workers1"), best.get(f"{label}_workers2")
            if w1 and w2:
                best[f"{label}_workers2_vs_workers1"] = {
                    "wall": round(w1["seconds"] / w2["seconds"], 3),
                    # workers 1's CPU over workers 2's critical path: the speed-up two free cores would give
                    "cpu_critical_path": round(w1["cpu_s"] / w2["critical_path_cpu_s"], 3)
                    if "critical_path_cpu_s" in w2
                    else None,
                }
        best["load_average"] = loads
        if a.baseline:
            report["baseline"] = str(a.baseline)
        report[f"image_check_{variant}"] = best
        print(f"image check: {variant} (load average at each round's start: {loads})")
        for name in names:
            b = best[name]
            split = f"; parent {b['parent_cpu_s']:.2f} + workers {b['worker_cpu_s']} CPU s" if b.get("worker_cpu_s") else ""
            print(
                f"  {name:<18} {b['seconds']:7.2f} s = {b['frames_per_s']:6.1f} frames/s ({b['ratio_vs_plain']:.2f}x the plain loop); "
                f"{b['cpu_s']:6.2f} CPU s = {b['frames_per_cpu_s']:6.1f} frames per CPU-second ({b['cpu_ratio_vs_plain']:.2f}x){split}"
            )
        for label in ("te_label", "baseline"):
            r = best.get(f"{label}_workers2_vs_workers1")
            if r:
                print(f"  {label} workers 2 / workers 1: {r['wall']:.2f}x wall, {r['cpu_critical_path']}x by CPU critical path")
    rss_report = {}
    for n_frames in (int(x) for x in a.rss_frames.split(",") if x):
        root_n, boxes_n = tile_dataset(base, a.out / f"tiled{n_frames}", n_frames)
        r = time_cli(lift_args(root_n, boxes_n, a.out / f"rss{n_frames}", 1, None))
        wall, rss = r["wall"], r["rss"]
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
