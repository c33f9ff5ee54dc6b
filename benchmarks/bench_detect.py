"""Detect throughput: the pipelined `te-label detect` stage against a bare `model.predict` loop.

    .venv/bin/python benchmarks/bench_detect.py [--frames 24] [--imgsz 640] [--model M] [--device cpu]
                                                [--repeats 2] [--json bench_out/bench_detect.json]

Both sides see the same frames of a generated sample (1600x900 CAM_FRONT JPEGs) in the same run,
with the same Ultralytics model and settings; decoding is counted for both:

- bare loop: per frame, decode the JPEG (the same decoder), then ``model.predict(image)``;
- pipelined: ``te_label.detect.stream.detect_frames`` (decode workers ahead of the model, rows
  written to a JSON-lines file as they come).

The model defaults to yolo26n built from its yaml with the 13 TE names (random weights: the
cost of a forward pass does not depend on the weights). Each side runs ``--repeats`` times after
a warm-up; the best time of each is used. Prints and saves images/s of both and the ratio
pipelined / bare.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--imgsz", type=int, default=640)
    ap.add_argument("--model", default=None, help="weights or model yaml (default: yolo26n yaml with TE names)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--decode-workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None, help="folder for the sample (default: a temporary one)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()

    from te_label.datasets.nuscenes import NuScenesAdapter
    from te_label.detect.boxes_file import BoxesWriter
    from te_label.detect.stream import detect_frames
    from te_label.detect.yolo import YoloDetector, decode_bgr, te_model_yaml
    from te_label.sample import generate_sample

    work = a.work or Path(tempfile.mkdtemp(prefix="te-bench-detect-"))
    sample = work / "sample"
    if not (sample / "nuscenes").is_dir():
        generate_sample(sample, frames=a.frames, seed=0, frames_per_scene=a.frames)
    model = a.model or str(te_model_yaml("yolo26n.yaml", work))
    det = YoloDetector(model, imgsz=a.imgsz, conf=0.25, device=a.device, batch=a.batch, decode_workers=a.decode_workers)
    adapter = NuScenesAdapter(sample / "nuscenes")
    keys = adapter.frame_keys()[: a.frames]
    views = [adapter.load_frame(k).camera("CAM_FRONT") for k in keys]
    yolo = det.model
    predict_kw = dict(imgsz=det.imgsz, conf=det.conf, iou=det.iou, max_det=det.max_det, device=det.device, verbose=False, save=False)
    if det.half:
        predict_kw["quantize"] = 16
    yolo.predict(decode_bgr(views[0], keys[0].frame_token), **predict_kw)  # warm-up: fuse, first-call costs

    def bare() -> float:
        t = time.perf_counter()
        n = 0
        for key, view in zip(keys, views):
            image = decode_bgr(view, key.frame_token)
            result = yolo.predict(image, **predict_kw)[0]
            n += len(result.boxes)
        return time.perf_counter() - t

    def pipelined() -> float:
        out = work / "boxes.jsonl"
        t = time.perf_counter()
        with BoxesWriter(out) as w:
            detect_frames(adapter, keys, det, w.write, log=lambda m: None)
        return time.perf_counter() - t

    bare_s, pipe_s = [], []
    for _ in range(max(1, a.repeats)):  # interleaved, so drift in machine load hits both
        bare_s.append(bare())
        pipe_s.append(pipelined())
    n = len(keys)
    import torch

    result = {
        "frames": n, "imgsz": a.imgsz, "device": det.device, "batch": det.batch, "decode_workers": det.decode_workers,
        "model": model, "torch_threads": torch.get_num_threads(), "cpus": os.cpu_count(), "machine": platform.machine(),
        "bare_loop_s": [round(x, 3) for x in bare_s], "pipelined_s": [round(x, 3) for x in pipe_s],
        "bare_images_per_s": round(n / min(bare_s), 3), "pipelined_images_per_s": round(n / min(pipe_s), 3),
        "ratio_pipelined_over_bare": round(min(bare_s) / min(pipe_s), 3),
    }
    print(json.dumps(result, indent=2))
    print(f"detect: pipelined {result['pipelined_images_per_s']} img/s vs bare predict loop {result['bare_images_per_s']} img/s "
          f"(decode counted for both): ratio {result['ratio_pipelined_over_bare']}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
