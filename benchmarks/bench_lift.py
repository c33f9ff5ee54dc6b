"""Lift throughput: te-label's lift against a plain per-step, per-box reference implementation.

Generated frames (no files): a 360-degree LiDAR sweep of nuScenes size (~35k points, one
LIDAR_TOP keyframe) and of NAVSIM size (~200k points, the merged cloud of its LiDARs), a front
camera (nuScenes CAM_FRONT 1600x900, or a NAVSIM-like CAM_F0 1920x1080), distinct ego poses at
camera and LiDAR time, and 20 traffic-element boxes per frame, each around a small cluster of
points on the element, some with points of a wall behind it.

Three implementations label the same frames with the size-prior reference and the reference
fusion rule:

- ``plain``: written here, the obvious way: for every box, transform the whole sweep step by step
  (LiDAR -> ego(t_lidar) -> world -> ego(t_cam) -> camera), project every point, mask the box,
  pick the LiDAR depth closest to the reference, back-project;
- ``project-nocull``: te-label's lift (one projection per camera, shared by the boxes) without the
  frustum cull;
- ``project``: te-label's lift as shipped (cull to the frustum of the boxes, then project).

Results are checked equal (same depth source and support, depths and centers within 1e-9 m),
then timed in CPU seconds of this process (``time.process_time``; one BLAS thread unless the
environment says otherwise), so that the figures are per core on a shared machine: frames per
CPU-second and the ratio to ``plain`` are printed and saved as JSON. The lift with the ``robust`` fusion rule is timed on the
same frames (``robust f/s``; ``robust cost``: its CPU time per frame over the reference rule's,
the best of ``--repeat`` x 3 alternating runs of the two, so that a busy machine skews both alike). Exit 1 when the NAVSIM-size ratio is below
``--min-ratio`` (5).

    .venv/bin/python benchmarks/bench_lift.py [--frames 4] [--repeat 5] [--json bench_out/bench_lift.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

# one BLAS thread (set before numpy loads its BLAS), as in te-label's workers: thin (N, 3) products are
# slower multi-threaded, and timings on a shared machine swing by 10x otherwise. Override by exporting them.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from te_label.foundation.geometry import SE3, PinholeCamera  # noqa: E402
from te_label.foundation.geometry.se3 import rotation_from_rpy  # noqa: E402
from te_label.foundation.records import CameraView, Detection2D, Frame, FrameKey, LidarSweep  # noqa: E402
from te_label.foundation.records.boxes import Box2D  # noqa: E402
from te_label.stages.depth.size_prior import SizePriorDepth  # noqa: E402
from te_label.stages.lift import FusionParams, lift_frame  # noqa: E402
from te_label.stages.lift import lifter as lifter_mod  # noqa: E402
from te_label.stages.lift import project as project_mod  # noqa: E402

# nuScenes CAM_FRONT / LIDAR_TOP calibration (ego <- sensor)
NUS_CAM = dict(fx=1266.417, cx=816.267, cy=491.507, w=1600, h=900)
NUS_EGO_SE3_CAM = SE3.from_quat_wxyz([0.49980, -0.50303, 0.49978, -0.49737], [1.70079, 0.01595, 1.51096])
NUS_EGO_SE3_LIDAR = SE3.from_quat_wxyz([0.70780, -0.00649, 0.01065, -0.70631], [0.94371, 0.0, 1.84023])
# NAVSIM-like front camera (CAM_F0 of nuPlan/OpenScene is 1920x1080) and a merged cloud in the ego frame
NAV_CAM = dict(fx=1545.0, cx=960.0, cy=560.0, w=1920, h=1080)
CAM_SE3_FORWARD = SE3(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), np.zeros(3))  # ego-like -> OpenCV
NAV_EGO_SE3_CAM = SE3(CAM_SE3_FORWARD.rotation.T, [1.5, 0.0, 1.6])
NAV_EGO_SE3_LIDAR = SE3.identity()

SIZES = {
    "nuscenes": (35_000, NUS_CAM, NUS_EGO_SE3_CAM, NUS_EGO_SE3_LIDAR),
    "navsim": (200_000, NAV_CAM, NAV_EGO_SE3_CAM, NAV_EGO_SE3_LIDAR),
}
NUM_BOXES = 20


def make_frame(kind: str, seed: int) -> tuple[Frame, list[Detection2D], np.ndarray]:
    n_points, c, ego_SE3_cam, ego_SE3_lidar = SIZES[kind]
    rng = np.random.default_rng([seed, n_points])
    cam = PinholeCamera(f"{kind}_front", c["fx"], c["fx"], c["cx"], c["cy"], c["w"], c["h"], ego_SE3_cam)
    world_SE3_ego_lidar = SE3(
        rotation_from_rpy(0.0, 0.0, rng.uniform(-np.pi, np.pi)), [rng.uniform(-500, 500), rng.uniform(-500, 500), 0.0]
    )
    ego_motion = SE3(rotation_from_rpy(0.0, 0.0, 0.002), [0.4, 0.01, 0.0])  # the ego moves ~0.4 m between LiDAR and camera time
    world_SE3_ego_cam = world_SE3_ego_lidar.compose(ego_motion)
    cam_SE3_lidar = world_SE3_ego_cam.compose(ego_SE3_cam).inverse().compose(world_SE3_ego_lidar.compose(ego_SE3_lidar))

    # traffic elements in the camera frame, a few points on each, a wall behind half of them
    te_cam = np.stack([rng.uniform(-8, 8, NUM_BOXES), rng.uniform(-5, 0.5, NUM_BOXES), rng.uniform(8, 70, NUM_BOXES)], axis=1)
    clouds = []
    for p in te_cam:
        k = int(rng.integers(0, 12))
        clouds.append(p + rng.normal(0, 0.12, (k, 3)))
        if rng.random() < 0.5:
            clouds.append(p + np.array([0, 0, rng.uniform(5, 20)]) + rng.normal(0, 0.3, (int(rng.integers(1, 8)), 3)))
    special_cam = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    special_lidar = cam_SE3_lidar.inverse().transform_points(special_cam)
    # the rest: ground ring, walls and clutter all around the sensor (LiDAR frame, z up)
    m = n_points - len(special_lidar)
    az = rng.uniform(-np.pi, np.pi, m)
    r = np.where(rng.random(m) < 0.6, rng.uniform(2, 40, m), rng.uniform(5, 90, m))
    z = np.where(rng.random(m) < 0.6, -1.8 + rng.normal(0, 0.03, m), rng.uniform(-1.8, 8.0, m))
    bulk = np.stack([r * np.cos(az), r * np.sin(az), z], axis=1)
    xyz = np.concatenate([bulk, special_lidar])
    rng.shuffle(xyz)
    points = np.concatenate([xyz, rng.uniform(0, 255, (len(xyz), 1)), np.zeros((len(xyz), 1))], axis=1).astype(np.float32)

    dets = []
    for i, p in enumerate(te_cam):
        u = c["fx"] * p[0] / p[2] + c["cx"]
        v = c["fx"] * p[1] / p[2] + c["cy"]
        h_px = max(c["fx"] * 0.9 / p[2], 6.0)
        w_px = h_px * 0.4
        box = Box2D(
            max(u - w_px / 2, 0.0), max(v - h_px / 2, 0.0), min(u + w_px / 2, c["w"] - 1.0), min(v + h_px / 2, c["h"] - 1.0)
        )
        if box.width_px > 1 and box.height_px > 1:
            dets.append(Detection2D(cam.name, box, int(rng.integers(0, 4)), 1.0, str(i)))
    key = FrameKey("bench", "log", "scene", "st", f"{kind}-{seed}", 0)
    view = CameraView(cam, Path("/nonexistent.jpg"), "x.jpg", 0, world_SE3_ego_cam)
    lidar = LidarSweep("LIDAR", Path("/nonexistent.bin"), "x.bin", 0, ego_SE3_lidar, world_SE3_ego_lidar, load=lambda: points)
    return Frame(key, (view,), lidar), dets, points


# -- the plain reference implementation ------------------------------------------------------------


def plain_lift(
    frame: Frame, dets: list[Detection2D], points: np.ndarray, params: FusionParams, prior: SizePriorDepth
) -> list[dict]:
    view = frame.cameras[0]
    cam = view.camera
    lidar = frame.lidar
    out = []
    for det in dets:
        # every step, for every box, over the whole sweep
        xyz = points[:, :3].astype(np.float64)
        p_ego_l = xyz @ lidar.ego_SE3_lidar.rotation.T + lidar.ego_SE3_lidar.translation
        p_world = p_ego_l @ lidar.world_SE3_ego.rotation.T + lidar.world_SE3_ego.translation
        ego_SE3_world = view.world_SE3_ego.inverse()
        p_ego_c = p_world @ ego_SE3_world.rotation.T + ego_SE3_world.translation
        cam_SE3_ego = cam.ego_SE3_cam.inverse()
        p_cam = p_ego_c @ cam_SE3_ego.rotation.T + cam_SE3_ego.translation
        front = p_cam[:, 2] > params.min_depth_m
        pc = p_cam[front]
        u = cam.fx_px * pc[:, 0] / pc[:, 2] + cam.cx_px
        v = cam.fy_px * pc[:, 1] / pc[:, 2] + cam.cy_px
        in_image = (u >= 0) & (u < cam.width_px) & (v >= 0) & (v < cam.height_px)
        b = det.box
        in_box = in_image & (u >= b.x_min_px) & (u <= b.x_max_px) & (v >= b.y_min_px) & (v <= b.y_max_px)
        depths = pc[in_box, 2]
        ref = prior.depth_of(det, cam.fx_px, cam.fy_px)
        source, z, support = "mono", ref, 0
        if depths.size:
            closest = depths[np.argmin(np.abs(depths - ref))]
            if abs(closest - ref) <= max(params.tolerance_abs_m, params.tolerance_rel * ref):
                band = np.abs(depths - closest) <= params.band_m
                source, z, support = "lidar", float(np.median(depths[band])), int(band.sum())
        cu, cv = b.center_px
        p = np.array([(cu - cam.cx_px) / cam.fx_px * z, (cv - cam.cy_px) / cam.fy_px * z, z])
        p_ego = cam.ego_SE3_cam.rotation @ p + cam.ego_SE3_cam.translation
        out.append(
            {"te_id": det.te_id, "depth_m": z, "source": source, "support": support, "n": int(depths.size), "center_ego_m": p_ego}
        )
    return out


# -- timing ------------------------------------------------------------------------------------------


def project_lift(frame, dets, points, params, prior):
    return lift_frame(frame, dets, prior, params, points)


def project_lift_nocull(frame, dets, points, params, prior):
    real = project_mod.project_to_camera
    lifter_mod.project_to_camera = lambda *a, **k: real(*a, **{**k, "cull": False})
    try:
        return lift_frame(frame, dets, prior, params, points)
    finally:
        lifter_mod.project_to_camera = real


def check_equal(plain: list[dict], tes, label: str) -> None:
    assert len(plain) == len(tes), label
    for a, t in zip(plain, tes):
        assert a["te_id"] == t.te_id and a["source"] == t.depth_source, (label, a, t)
        assert a["n"] == t.num_lidar_points and a["support"] == t.num_support_points, (label, a, t)
        assert abs(a["depth_m"] - t.depth_m) <= 1e-9, (label, a["depth_m"], t.depth_m)
        assert np.abs(a["center_ego_m"] - np.array(t.center_ego_m)).max() <= 1e-9, label


def time_frames(fn, frames, params, prior, repeat: int) -> float:
    """Best-of-``repeat`` CPU seconds per frame over all frames (process time: the machine is shared, one thread)."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()
        for frame, dets, points in frames:
            fn(frame, dets, points, params, prior)
        best = min(best, (time.process_time() - t0) / len(frames))
    return best


def cpu_cost_ratio(frames, params_a, params_b, prior, repeat: int) -> float:
    """Best CPU seconds per frame of ``params_b`` over ``params_a``, the two run alternately."""
    best = [float("inf"), float("inf")]
    for _ in range(repeat):
        for k, params in enumerate((params_a, params_b)):
            t0 = time.process_time()
            for frame, dets, points in frames:
                project_lift(frame, dets, points, params, prior)
            best[k] = min(best[k], (time.process_time() - t0) / len(frames))
    return best[1] / best[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=4, help="generated frames per size")
    ap.add_argument("--repeat", type=int, default=5, help="timing repeats of te-label's lift (best is kept)")
    ap.add_argument("--json", type=Path, default=REPO / "bench_out" / "bench_lift.json")
    ap.add_argument("--min-ratio", type=float, default=5.0, help="fail (exit 1) when the NAVSIM-size ratio is below this")
    args = ap.parse_args(argv)
    params, prior = FusionParams(method="reference"), SizePriorDepth()
    results = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "boxes_per_frame": NUM_BOXES,
        "frames_per_size": args.frames,
        "timer": "time.process_time (frames per CPU-second)",
        "load_average_start": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "sizes": {},
    }
    print(
        "frames per CPU-second\n"
        f"{'size':<10}{'points':>8}{'boxes':>7}{'plain f/s':>11}{'nocull f/s':>12}{'project f/s':>13}{'ratio':>8}{'cull gain':>11}"
        f"{'robust f/s':>12}{'robust cost':>13}"
    )
    robust_params = dataclasses.replace(params, method="robust")
    for kind in SIZES:
        frames = [make_frame(kind, s) for s in range(args.frames)]
        for frame, dets, points in frames:
            plain = plain_lift(frame, dets, points, params, prior)
            check_equal(plain, project_lift(frame, dets, points, params, prior), f"{kind} project")
            check_equal(plain, project_lift_nocull(frame, dets, points, params, prior), f"{kind} nocull")
        t_plain = time_frames(plain_lift, frames, params, prior, 1)  # seconds per frame: one pass is stable enough
        t_nocull = time_frames(project_lift_nocull, frames, params, prior, args.repeat)
        t_proj = time_frames(project_lift, frames, params, prior, args.repeat)
        t_robust = time_frames(project_lift, frames, robust_params, prior, args.repeat)
        robust_cost = cpu_cost_ratio(frames, params, robust_params, prior, 3 * args.repeat)
        n_points = int(np.mean([len(p) for _, _, p in frames]))
        n_boxes = float(np.mean([len(d) for _, d, _ in frames]))
        row = {
            "points": n_points,
            "boxes": n_boxes,
            "plain_frames_per_cpu_s": 1 / t_plain,
            "project_nocull_frames_per_cpu_s": 1 / t_nocull,
            "project_frames_per_cpu_s": 1 / t_proj,
            "ratio_vs_plain": t_plain / t_proj,
            "cull_gain": t_nocull / t_proj,
            "plain_cpu_ms": 1e3 * t_plain,
            "project_cpu_ms": 1e3 * t_proj,
            "project_nocull_cpu_ms": 1e3 * t_nocull,
            "robust_cpu_ms": 1e3 * t_robust,
            "robust_frames_per_cpu_s": 1 / t_robust,
            "robust_cost_vs_reference": robust_cost,
        }
        results["sizes"][kind] = row
        print(
            f"{kind:<10}{n_points:>8}{n_boxes:>7.1f}{row['plain_frames_per_cpu_s']:>11.1f}{row['project_nocull_frames_per_cpu_s']:>12.1f}"
            f"{row['project_frames_per_cpu_s']:>13.1f}{row['ratio_vs_plain']:>7.1f}x{row['cull_gain']:>10.2f}x"
            f"{row['robust_frames_per_cpu_s']:>12.1f}{row['robust_cost_vs_reference']:>12.2f}x"
        )
    results["load_average_end"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(f"results: {args.json}")
    ratio = results["sizes"]["navsim"]["ratio_vs_plain"]
    if ratio < args.min_ratio:
        print(f"FAIL: the lift is {ratio:.1f}x the plain reference on NAVSIM-size frames (< {args.min_ratio}x)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
