"""Detect throughput: the pipelined `te-label detect` stage against a bare `model.predict` loop.

    .venv/bin/python benchmarks/bench_detect.py [--frames 16] [--imgsz 1280] [--model M] [--device cpu]
                                                [--decode-workers default,2] [--repeats 5] [--letterbox-ab]
                                                [--json bench_out/bench_detect.json]

Both sides see the same frames of a generated sample (1600x900 CAM_FRONT JPEGs) in the same run,
with the same Ultralytics model and settings; decoding is counted for both:

- bare loop: per frame, decode the JPEG (the same decoder), then ``model.predict(image)``;
- pipelined: ``te_label.stages.detect.stream.detect_frames`` (decode workers ahead of the model, rows
  written to a JSON-lines file as they come), once per ``--decode-workers`` value ("default" is
  the stage's own choice: 1 on CPU, 4 on CUDA);
- for reference, the parts: the model alone over images decoded beforehand, and decoding alone.
  ``(decode + model) / model`` bounds what overlapping them can gain.

The model defaults to yolo26n built from its yaml with the 13 TE names (random weights: the
cost of a forward pass does not depend on the weights). After a warm-up, the variants run
interleaved ``--repeats`` times (so drift in the machine's load hits all of them); the ratio
uses each side's best time, and the ratio of the medians is printed beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--imgsz", type=int, default=1280)
    ap.add_argument("--model", default=None, help="weights or model yaml (default: yolo26n yaml with TE names)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--decode-workers", default="default,2", help="comma-separated: decode threads per pipelined variant")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument(
        "--letterbox-ab", action="store_true", help="also run the default detector with the letterbox on the other side"
    )
    ap.add_argument("--work", type=Path, default=None, help="folder for the sample (default: a temporary one)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()

    from te_label.io.datasets.nuscenes import NuScenesAdapter
    from te_label.sample import generate_sample
    from te_label.stages.detect.boxes_file import BoxesWriter
    from te_label.stages.detect.stream import detect_frames
    from te_label.stages.detect.yolo import YoloDetector, decode_bgr, te_model_yaml

    work = a.work or Path(tempfile.mkdtemp(prefix="te-bench-detect-"))
    sample = work / "sample"
    if not (sample / "nuscenes").is_dir():
        # the easy sample, pinned: the throughput figures in docs/benchmarks.md were measured on it
        generate_sample(sample, frames=a.frames, seed=0, frames_per_scene=a.frames, realism="easy")
    model = a.model or str(te_model_yaml("yolo26n.yaml", work))
    workers = [None if w.strip() == "default" else int(w) for w in a.decode_workers.split(",")]
    detectors = {
        w: YoloDetector(model, imgsz=a.imgsz, conf=0.25, device=a.device, batch=a.batch, decode_workers=w) for w in workers
    }
    det = next(iter(detectors.values()))
    adapter = NuScenesAdapter(sample / "nuscenes")
    keys = adapter.frame_keys()[: a.frames]
    views = [adapter.load_frame(k).camera("CAM_FRONT") for k in keys]
    yolo = det.model
    predict_kw = dict(
        imgsz=det.imgsz, conf=det.conf, iou=det.iou, max_det=det.max_det, device=det.device, verbose=False, save=False
    )
    if det.half:
        predict_kw["quantize"] = 16
    yolo.predict(decode_bgr(views[0], keys[0].frame_token), **predict_kw)  # warm-up: fuse, first-call costs
    decoded = [decode_bgr(v, k.frame_token) for k, v in zip(keys, views)]

    def bare() -> float:
        t = time.perf_counter()
        for key, view in zip(keys, views):
            image = decode_bgr(view, key.frame_token)
            yolo.predict(image, **predict_kw)
        return time.perf_counter() - t

    def model_only() -> float:
        t = time.perf_counter()
        for image in decoded:
            yolo.predict(image, **predict_kw)
        return time.perf_counter() - t

    def decode_only() -> float:
        t = time.perf_counter()
        for key, view in zip(keys, views):
            decode_bgr(view, key.frame_token)
        return time.perf_counter() - t

    def pipelined(d) -> float:
        out = work / "boxes.jsonl"
        t = time.perf_counter()
        with BoxesWriter(out) as w:
            detect_frames(adapter, keys, d, w.write, log=lambda m: None)
        return time.perf_counter() - t

    variants = {"bare": bare, "model_only": model_only, "decode_only": decode_only}
    for w, d in detectors.items():
        variants[f"pipelined_decode_workers_{d.decode_workers}" + ("_default" if w is None else "")] = lambda d=d: pipelined(d)
    if a.letterbox_ab:  # the default detector with the letterbox moved back into the model's thread
        import copy

        d_main = copy.copy(det)
        d_main.letterbox_in_workers = not det.letterbox_in_workers
        where = "main_thread" if det.letterbox_in_workers else "workers"
        variants[f"pipelined_decode_workers_{det.decode_workers}_letterbox_in_{where}"] = lambda: pipelined(d_main)
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(max(1, a.repeats)):  # interleaved, so drift in machine load hits every variant
        for name, fn in variants.items():
            times[name].append(fn())
    n = len(keys)
    import torch

    best = {k: min(v) for k, v in times.items()}
    median = {k: statistics.median(v) for k, v in times.items()}
    result = {
        "frames": n,
        "imgsz": a.imgsz,
        "device": det.device,
        "batch": det.batch,
        "model": model,
        "torch_threads": torch.get_num_threads(),
        "cpus": os.cpu_count(),
        "machine": platform.machine(),
        "repeats": a.repeats,
        "seconds": {k: [round(x, 3) for x in v] for k, v in times.items()},
        "images_per_s_best": {k: round(n / v, 3) for k, v in best.items()},
        "ms_per_image_best": {k: round(1e3 * v / n, 1) for k, v in best.items()},
        "overlap_bound": round((best["decode_only"] + best["model_only"]) / best["model_only"], 3),
        "ratio_pipelined_over_bare": {k: round(best["bare"] / v, 3) for k, v in best.items() if k.startswith("pipelined")},
        "ratio_pipelined_over_bare_median": {
            k: round(median["bare"] / v, 3) for k, v in median.items() if k.startswith("pipelined")
        },
    }
    print(json.dumps(result, indent=2))
    ms = result["ms_per_image_best"]
    print(
        f"detect at {a.imgsz} px, {n} frames, best of {a.repeats}: bare loop {ms['bare']} ms/image "
        f"(model alone {ms['model_only']}, decode alone {ms['decode_only']}; overlap could gain at most "
        f"{result['overlap_bound']}x)"
    )
    for k, r in result["ratio_pipelined_over_bare"].items():
        print(f"  {k}: {ms[k]} ms/image, ratio pipelined / bare {r} (medians: {result['ratio_pipelined_over_bare_median'][k]})")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
