"""The model path on a GPU: decode -> detect -> depth -> lift, batched, against a bare sequential loop.

    .venv/bin/python benchmarks/bench_gpu.py [--device cuda] [--frames 64] [--json bench_out/bench_gpu.json]
    .venv/bin/python benchmarks/bench_gpu.py --device cpu --frames 4      # smoke mode (no GPU)

Frames: te-label's generated sample (nuScenes layout, 1600x900, LiDAR and TEs the built-in
detector finds), and the same frames resized to 1920x1080 with the intrinsics scaled (a
NAVSIM-size camera). Models: the built-in detector at ``--imgsz`` (1280) with multi-scale TTA
(``--tta`` 0.7,1.0,1.4, boxes fused by WBF) and a Depth Anything V2 Small of the real
architecture (transformers config: DINOv2-S backbone, DPT neck 48-384, 518 px input) with
random weights, saved to a temporary folder and loaded by te-label's ``depth-anything``
backend (the weights do not change the cost; nothing is downloaded). FP16 on CUDA.

Runs, per image size, in the same process: the bare sequential loop (per frame: decode for the
detector, detect at batch 1, the depth network reading its image again, the lift) and
``te_label.pipeline.batched.BatchedModelStage`` at each ``--batches`` x ``--decode-workers``.
Printed: frames/s, the ratio to the bare loop, mean GPU utilisation (NVML or nvidia-smi,
sampled every 0.1 s; n/a on the CPU) and the per-stage split (seconds in detect / depth / lift,
decode summed over the workers, and the time the models waited for decoded frames).

Without CUDA (and ``--device`` not cpu) it prints why and exits 0. ``--device cpu`` is the smoke
mode: the first size, batches 1 and 4, 1 and 2 workers, FP32, the detector at 320 px and the
depth network at 140 px (the same architecture; it checks the path runs, its figures mean nothing).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CUDA_SIZES = ((1600, 900), (1920, 1080))


def build_depth_anything_v2_small(folder: Path, input_px: int = 518) -> Path:
    """Depth Anything V2 Small's architecture (metric head, 80 m) with random weights, saved with its processor.

    The numbers are those of depth-anything/Depth-Anything-V2-Small-hf's config.json: a DINOv2
    ViT-S/14 backbone (384 wide, 12 layers, 6 heads, features of layers 3/6/9/12), reassemble
    factors 4/2/1/0.5, neck 48/96/192/384, fusion 64, head 32; the processor resizes keeping
    the aspect ratio to a multiple of 14 near ``input_px`` (518) without padding.
    """
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessor

    torch.manual_seed(0)
    backbone = Dinov2Config(
        image_size=518,
        patch_size=14,
        hidden_size=384,
        num_hidden_layers=12,
        num_attention_heads=6,
        mlp_ratio=4,
        out_indices=[3, 6, 9, 12],
        reshape_hidden_states=False,
    )
    config = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=384,
        reassemble_factors=[4, 2, 1, 0.5],
        neck_hidden_sizes=[48, 96, 192, 384],
        fusion_hidden_size=64,
        head_hidden_size=32,
        depth_estimation_type="metric",
        max_depth=80,
    )
    DepthAnythingForDepthEstimation(config).eval().save_pretrained(folder)
    DPTImageProcessor(
        do_resize=True,
        size={"height": input_px, "width": input_px},
        keep_aspect_ratio=True,
        ensure_multiple_of=14,
        do_pad=False,
        resample=3,  # bicubic
        image_mean=[0.485, 0.456, 0.406],
        image_std=[0.229, 0.224, 0.225],
    ).save_pretrained(folder)
    return folder


def resized_loader(adapter, size: tuple[int, int], folder: Path) -> Callable:
    """``load_frame`` of the sample with its camera images resized to ``size`` and the intrinsics scaled."""
    import cv2

    from te_label.foundation.geometry import PinholeCamera

    w, h = size

    def load(key):
        frame = adapter.load_frame(key)
        views = []
        for v in frame.cameras:
            cam = v.camera
            if (cam.width_px, cam.height_px) == size:
                views.append(v)
                continue
            out = folder / f"{w}x{h}" / v.image_relpath
            if not out.exists():
                out.parent.mkdir(parents=True, exist_ok=True)
                img = cv2.resize(cv2.imread(str(v.image_path)), size, interpolation=cv2.INTER_AREA)
                cv2.imwrite(str(out), img, [cv2.IMWRITE_JPEG_QUALITY, 90])
            sx, sy = w / cam.width_px, h / cam.height_px
            K = np.diag([sx, sy, 1.0]) @ cam.K  # continuous pixel coordinates scale with the image
            views.append(dataclasses.replace(v, camera=PinholeCamera.from_K(cam.name, K, w, h, cam.ego_SE3_cam), image_path=out))
        return dataclasses.replace(frame, cameras=tuple(views))

    return load


class GpuSampler:
    """Mean GPU utilisation (%) while running: NVML where pynvml imports, else nvidia-smi; None on the CPU."""

    def __init__(self, device: str) -> None:
        self.device, self.samples, self._stop = device, [], threading.Event()
        self._read = self._reader() if device.startswith("cuda") else None

    def _reader(self) -> Optional[Callable[[], float]]:
        index = int(self.device.split(":")[1]) if ":" in self.device else 0
        try:
            import pynvml

            pynvml.nvmlInit()
            handle = pynvml.nvmlDeviceGetHandleByIndex(index)
            return lambda: float(pynvml.nvmlDeviceGetUtilizationRates(handle).gpu)
        except Exception:  # noqa: BLE001 - no NVML binding: fall back to the command line tool
            if shutil.which("nvidia-smi") is None:
                return None
            cmd = ["nvidia-smi", f"--id={index}", "--query-gpu=utilization.gpu", "--format=csv,noheader,nounits"]
            return lambda: float(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.split()[0])

    def __enter__(self) -> "GpuSampler":
        if self._read is not None:
            self._thread = threading.Thread(target=self._loop, daemon=True)
            self._thread.start()
        return self

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.samples.append(self._read())  # type: ignore[misc]
            except Exception:  # noqa: BLE001 - a failed sample is skipped
                pass
            self._stop.wait(0.1)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._read is not None:
            self._thread.join()

    @property
    def mean(self) -> Optional[float]:
        return round(float(np.mean(self.samples)), 1) if self.samples else None


def sync(device: str) -> None:
    if device.startswith("cuda"):
        import torch

        torch.cuda.synchronize()


def bare_loop(keys, load, detector, depth, fusion, device: str) -> dict:
    """Per frame, one after the other: decode, detect (batch 1), depth reading its own image, lift."""
    from te_label.io.datasets.images import decode_bgr
    from te_label.stages.lift import lift_frame

    split = {"decode": 0.0, "detect": 0.0, "depth+lift": 0.0}
    detector.batch = 1
    n_boxes = 0
    t_start = time.perf_counter()
    for key in keys:
        t0 = time.perf_counter()
        frame = load(key)
        images = [decode_bgr(frame.camera(c), key.frame_token) for c in detector.cameras]
        points = frame.lidar.load() if frame.lidar is not None else None
        t1 = time.perf_counter()
        dets = []
        for cam, raw in zip(detector.cameras, detector.detect_images(images)):
            dets.extend(detector.detections(cam, raw))
        t2 = time.perf_counter()
        n_boxes += len(dets)
        lift_frame(frame, dets, depth, fusion, points)  # the depth backend reads and decodes the image again
        sync(device)
        t3 = time.perf_counter()
        split["decode"] += t1 - t0
        split["detect"] += t2 - t1
        split["depth+lift"] += t3 - t2
    wall = time.perf_counter() - t_start
    return {"seconds": round(wall, 3), "frames_per_s": round(len(keys) / wall, 3), "boxes": n_boxes, "split_s": split}


def staged(keys, load, detector, depth, fusion, device: str, batch: int, workers: int) -> dict:
    from te_label.pipeline.batched import BatchedModelStage

    stage = BatchedModelStage(load, detector, depth, fusion, batch=batch, decode_workers=workers)
    t0 = time.perf_counter()
    results = list(stage.run(keys))
    sync(device)
    wall = time.perf_counter() - t0
    errors = [r.error for r in results if r.error]
    if errors:
        raise SystemExit(f"the batched stage failed on {len(errors)} frame(s): {errors[:3]}")
    return {
        "seconds": round(wall, 3),
        "frames_per_s": round(len(keys) / wall, 3),
        "boxes": sum(len(r.detections) for r in results),
        "split_s": stage.seconds.as_dict(),
    }


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda", help="cuda, cuda:N, or cpu (the smoke mode)")
    ap.add_argument("--frames", type=int, default=64, help="frames per run (the sample's frames, cycled)")
    ap.add_argument("--batches", default=None, help="batch sizes (default 1,4,8; smoke 1,4)")
    ap.add_argument("--decode-workers", default="1,2")
    ap.add_argument("--sizes", default=None, help="image sizes WxH (default 1600x900,1920x1080; smoke the first)")
    ap.add_argument("--imgsz", type=int, default=None, help="detector input size (default 1280; smoke 320)")
    ap.add_argument("--tta", default="0.7,1.0,1.4", help="detector TTA scales ('' for none)")
    ap.add_argument(
        "--depth-input-px", type=int, default=None, help="Depth Anything input size (default 518 as the model; smoke 140)"
    )
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    import torch

    device = a.device.strip().lower()
    smoke = device == "cpu"
    if not smoke and not torch.cuda.is_available():
        print("skipped: no CUDA GPU (torch.cuda.is_available() is False); `--device cpu --frames 4` is the smoke mode")
        return 0
    sizes = [tuple(int(x) for x in s.split("x")) for s in (a.sizes or ("1600x900" if smoke else "1600x900,1920x1080")).split(",")]
    batches = [int(x) for x in (a.batches or ("1,4" if smoke else "1,4,8")).split(",")]
    workers_list = [int(x) for x in a.decode_workers.split(",")]
    tta = tuple(float(x) for x in a.tta.split(",")) if a.tta else None
    a.imgsz = a.imgsz or (320 if smoke else 1280)
    a.depth_input_px = a.depth_input_px or (140 if smoke else 518)

    from te_label.io.datasets.nuscenes import NuScenesAdapter
    from te_label.sample import generate_sample
    from te_label.stages.depth import open_depth_backend
    from te_label.stages.detect.yolo import YoloDetector
    from te_label.stages.lift import FusionParams

    tmp = Path(tempfile.mkdtemp(prefix="te-bench-gpu-"))
    try:
        # the easy sample, pinned: the throughput figures in docs/benchmarks.md were measured on it
        generate_sample(tmp / "sample", frames=min(max(a.frames, 2), 20), seed=0, frames_per_scene=20, realism="easy")
        adapter = NuScenesAdapter(tmp / "sample" / "nuscenes")
        base = adapter.frame_keys()
        keys = [base[i % len(base)] for i in range(a.frames)]
        detector = YoloDetector("te-label-sample", cameras=adapter.cameras, imgsz=a.imgsz, device=device, tta_scales=tta)
        model_dir = build_depth_anything_v2_small(tmp / "da-v2-small", a.depth_input_px)
        depth = open_depth_backend("depth-anything", model=str(model_dir), device=device, batch=max(batches))
        if not smoke:
            depth.model.half()  # FP16 (the detector runs FP16 on CUDA by itself)
        fusion = FusionParams()
        report: dict = {
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
            "load_average": os.getloadavg(),
            "device": torch.cuda.get_device_name(0) if not smoke else "cpu",
            "smoke": smoke,
            "frames": a.frames,
            "detector": {"imgsz": detector.imgsz, "tta_scales": list(tta) if tta else None, "half": detector.half},
            "depth": {"model": "Depth Anything V2 Small architecture, random weights", "input_px": a.depth_input_px},
            "sizes": {},
        }
        print(f"device {report['device']}, {a.frames} frames per run, detector {detector.imgsz} px TTA {tta}")
        for size in sizes:
            load = resized_loader(adapter, size, tmp / "resized")
            for k in base:  # write the resized images before timing
                load(k)
            bare_loop(keys[:2], load, detector, depth, fusion, device)  # warm-up: first-call costs, cudnn
            with GpuSampler(device) as gpu:
                bare = bare_loop(keys, load, detector, depth, fusion, device)
            bare["gpu_util_pct"] = gpu.mean
            name = f"{size[0]}x{size[1]}"
            runs = {"bare_loop": bare}
            print(
                f"\n{name}  bare sequential loop: {bare['frames_per_s']:.2f} frames/s, GPU {gpu.mean} %, split {bare['split_s']}"
            )
            for batch in batches:
                for workers in workers_list:
                    with GpuSampler(device) as gpu:
                        r = staged(keys, load, detector, depth, fusion, device, batch, workers)
                    r["gpu_util_pct"] = gpu.mean
                    r["ratio_vs_bare"] = round(r["frames_per_s"] / bare["frames_per_s"], 3)
                    if r["boxes"] != bare["boxes"]:
                        print(f"  note: {r['boxes']} boxes batched vs {bare['boxes']} in the bare loop (batch padding)")
                    runs[f"batch{batch}_workers{workers}"] = r
                    print(
                        f"{name}  batch {batch} workers {workers}: {r['frames_per_s']:.2f} frames/s = {r['ratio_vs_bare']:.2f}x bare, "
                        f"GPU {gpu.mean} %, split {r['split_s']}"
                    )
            report["sizes"][name] = runs
        if a.json:
            a.json.parent.mkdir(parents=True, exist_ok=True)
            a.json.write_text(json.dumps(report, indent=2) + "\n")
            print(f"saved {a.json}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
