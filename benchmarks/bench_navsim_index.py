"""NAVSIM start-up on a large selection: time and peak memory to open the adapter, with and without --tokens.

Generates a split of ``--logs`` log pickles (default 100) of ``--frames`` frames each (default 200),
frame dicts with the keys and array sizes OpenScene's writer gives them (eight cameras with
calibration, ``can_bus``, ``anns`` with ``--boxes`` 3D boxes and their token lists, ...), and only
empty sensor folders (start-up reads no sensor file). Then, each in a fresh process (so that
``ru_maxrss`` is that scenario's peak resident memory), it opens the adapter and labels-loads
``--load`` frames (``load_frame``: the frame dicts, no image or LiDAR):

- ``all``: every frame of the split;
- ``tokens``: ``--tokens`` frames (default 20) of one log, given as a token list;

each with an empty index cache (``cold``: the first run over a split) and with the cache the cold
run wrote (``warm``: every later run and every spawned worker). ``--baseline PATH`` runs the same
scenarios with the te-label tree at PATH (e.g. the main branch) on PYTHONPATH, for before/after.

    .venv/bin/python benchmarks/bench_navsim_index.py [--logs 100] [--frames 200] [--json bench_out/navsim_index.json]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
R_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
K = np.array([[1545.0, 0.0, 960.0], [0.0, 1545.0, 560.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.356, 0.172, -0.00213, 0.000464, -0.0509])


def _tok(*parts: object) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()[:16]


def write_split(root: Path, logs: int, frames: int, boxes: int, seed: int = 0) -> list[list[str]]:
    """The split's pickles under root/navsim_logs/trainval (and an empty sensor_blobs/trainval); tokens per log."""
    rng = np.random.default_rng(seed)
    logs_dir = root / "navsim_logs" / "trainval"
    logs_dir.mkdir(parents=True, exist_ok=True)
    (root / "sensor_blobs" / "trainval").mkdir(parents=True, exist_ok=True)
    tokens = []
    for li in range(logs):
        log = f"2021.{5 + li % 6:02d}.{1 + li % 28:02d}.12.00.{li % 60:02d}_veh-{li % 50:02d}_{li:05d}_{li + 1:05d}"
        dicts, toks = [], []
        for i in range(frames):
            token = _tok(seed, li, i)
            toks.append(token)
            cams = {
                c: {
                    "data_path": f"{log}/{c}/{_tok(seed, li, i, c)}.jpg",
                    "sensor2lidar_rotation": R_CAM.copy(),
                    "sensor2lidar_translation": rng.normal(size=3),
                    "cam_intrinsic": K.copy(),
                    "distortion": DIST.copy(),
                }
                for c in CAMERAS
            }
            dicts.append(
                {
                    "token": token,
                    "frame_idx": i,
                    "timestamp": 1620857010000000 + li * 10**9 + i * 500_000,
                    "log_name": log,
                    "log_token": _tok(seed, li, "log"),
                    "scene_name": f"log-{li:04d}-scene-{i // 40}",
                    "scene_token": _tok(seed, li, i // 40),
                    "map_location": "us-nv-las-vegas-strip",
                    "roadblock_ids": [str(x) for x in rng.integers(10000, 99999, 12)],
                    "vehicle_name": "veh-35",
                    "can_bus": rng.normal(size=18),
                    "lidar_path": f"{log}/MergedPointCloud/{_tok(seed, li, i, 'l')}.pcd",
                    "lidar2ego_translation": np.zeros(3),
                    "lidar2ego_rotation": [1.0, 0.0, 0.0, 0.0],
                    "ego2global_translation": rng.normal(size=3),
                    "ego2global_rotation": np.array([1.0, 0.0, 0.0, 0.0]),
                    "ego_dynamic_state": list(rng.normal(size=4)),
                    "traffic_lights": [(int(x), bool(x % 2)) for x in rng.integers(0, 10**6, 6)],
                    "driving_command": np.array([0, 1, 0, 0]),
                    "cams": cams,
                    "sample_prev": None,
                    "sample_next": None,
                    "ego2global": np.eye(4),
                    "lidar2ego": np.eye(4),
                    "lidar2global": np.eye(4),
                    "anns": {
                        "gt_boxes": rng.normal(size=(boxes, 7)),
                        "gt_names": np.array(["vehicle"] * boxes),
                        "gt_velocity_3d": rng.normal(size=(boxes, 3)),
                        "instance_tokens": [_tok(seed, li, i, "i", k) for k in range(boxes)],
                        "track_tokens": [_tok(seed, li, "t", k) for k in range(boxes)],
                    },
                }
            )
        with (logs_dir / f"{log}.pkl").open("wb") as fh:
            pickle.dump(dicts, fh, protocol=pickle.HIGHEST_PROTOCOL)
        tokens.append(toks)
    return tokens


_CHILD = r"""
import json, resource, sys, time
t0 = time.perf_counter()
from te_label.io.datasets.navsim import NavsimAdapter
root, tokens, load = sys.argv[1], sys.argv[2], int(sys.argv[3])
t_import = time.perf_counter() - t0
t1 = time.perf_counter()
a = NavsimAdapter(root, tokens=tokens if tokens != "-" else None)
keys = a.frame_keys()
t_open = time.perf_counter() - t1
t2 = time.perf_counter()
for k in keys[:load]:
    a.load_frame(k)
t_load = time.perf_counter() - t2
print(json.dumps({"frames": len(keys), "open_s": t_open, "load_s": t_load, "loaded": min(load, len(keys)),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "index_pickles_read": getattr(a, "index_pickles_read", None)}))
"""


def _child(tree: Path, root: Path, tokens: str, load: int, cache: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), TE_LABEL_CACHE_DIR=str(cache), OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(root), tokens, str(load)], capture_output=True, text=True, env=env, cwd=root.parent
    )  # not this folder: "" on sys.path would shadow PYTHONPATH
    if proc.returncode != 0:
        raise SystemExit(f"scenario failed: {proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--logs", type=int, default=100)
    ap.add_argument("--frames", type=int, default=200, help="frames per log")
    ap.add_argument("--boxes", type=int, default=60, help="annotated 3D boxes per frame (anns)")
    ap.add_argument("--tokens", type=int, default=20, help="frames selected by token (of one log)")
    ap.add_argument("--load", type=int, default=20, help="frames load_frame'd after opening")
    ap.add_argument("--baseline", type=Path, default=None, help="another te-label tree to run the same scenarios with")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="te-label-navsim-bench-"))
    try:
        root = work / "openscene"
        tokens = write_split(root, args.logs, args.frames, args.boxes)
        size_mb = sum(p.stat().st_size for p in (root / "navsim_logs" / "trainval").glob("*.pkl")) / 2**20
        token_file = work / "tokens.txt"
        token_file.write_text("\n".join(tokens[args.logs // 2][: args.tokens]) + "\n")
        trees = [("this", REPO)] + ([("baseline", args.baseline.resolve())] if args.baseline else [])
        results = []
        print(f"{args.logs} logs x {args.frames} frames, {size_mb:.0f} MB of pickles; load_frame x {args.load}")
        print(
            f"{'tree':9s} {'selection':9s} {'cache':5s} {'frames':>7s} {'open s':>7s} {'load s':>7s} {'peak RSS MB':>12s} {'pickles read':>13s}"
        )
        for name, tree in trees:
            cache = work / f"cache-{name}"
            for sel, tok in (("all", "-"), ("tokens", str(token_file))):
                for state in ("cold", "warm"):
                    if state == "cold":
                        shutil.rmtree(cache, ignore_errors=True)
                    r = _child(tree, root, tok, args.load, cache)
                    r.update(tree=name, selection=sel, cache=state)
                    results.append(r)
                    print(
                        f"{name:9s} {sel:9s} {state:5s} {r['frames']:7d} {r['open_s']:7.2f} {r['load_s']:7.2f} "
                        f"{r['peak_rss_mb']:12.0f} {str(r['index_pickles_read']):>13s}"
                    )
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(
                json.dumps(
                    {"logs": args.logs, "frames_per_log": args.frames, "pickles_mb": size_mb, "results": results}, indent=2
                )
                + "\n"
            )
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
