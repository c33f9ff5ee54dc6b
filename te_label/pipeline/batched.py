"""The model path batched across frames: decode -> detect -> dense depth -> lift, for a GPU.

``BatchedModelStage`` takes frame keys and gives, in order, each frame's detections and lifted
elements. Decode workers (threads: OpenCV's decoder and resize release the GIL) load the frame,
read and decode each camera image once into the frame's ``FrameImages`` (the detector and the
depth network share the array), letterbox it for the detector where the detector wants that done
beside the decode (on CUDA), and read the sweep. The calling thread takes ``batch`` frames at a
time: one detector pass over all their images (per TTA scale), one depth pass per ``batch``
camera images that have boxes (images without boxes never reach the network), then the lift
of each frame with those maps. A frame that fails (a missing image, a bad box) comes back with
its error; the others go on.

It is what ``make bench-gpu`` measures (``benchmarks/bench_gpu.py``); the per-frame labeller
(``te_label.pipeline.labeller``) is what ``te-label run`` uses today.
"""

from __future__ import annotations

import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Optional, Sequence

import numpy as np

from te_label.foundation.errors import FrameError
from te_label.foundation.records import CameraView, Detection2D, Frame, FrameKey
from te_label.io.datasets.images import FrameImages
from te_label.stages.depth import BoxDepth
from te_label.stages.depth.dense import DenseDepthBackend, DepthMap, sample_boxes
from te_label.stages.detect.yolo import Letterboxed, YoloDetector
from te_label.stages.lift import FusionParams, lift_frame


@dataclass
class StageSeconds:
    """Where the time went: ``wait`` is the calling thread waiting for decoded frames."""

    decode: float = 0.0  # summed over the decode workers (overlaps the rest)
    detect: float = 0.0
    depth: float = 0.0
    lift: float = 0.0
    wait: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return {k: round(v, 4) for k, v in vars(self).items()}


@dataclass
class LabelledFrame:
    key: FrameKey
    detections: list[Detection2D] = field(default_factory=list)
    elements: list = field(default_factory=list)  # TrafficElement3D / UnliftedTE, detection order
    error: Optional[str] = None


class _MapsOfFrame:
    """A depth backend over maps already computed for this frame (what the lift asks for)."""

    provides_reference = True
    reads_images = False  # the maps are there already

    def __init__(self, backend: DenseDepthBackend, maps: dict[str, DepthMap]) -> None:
        self.name, self.backend, self.maps = backend.name, backend, maps

    def __getattr__(self, name: str) -> object:  # the rest (e.g. reference_sigma_log) is the backend's
        if name == "backend":
            raise AttributeError(name)
        return getattr(self.backend, name)

    def estimate_views(self, frame: Frame, items: Sequence[tuple[CameraView, Sequence[Detection2D]]]) -> list[list[BoxDepth]]:
        b = self.backend
        return [
            sample_boxes(self.maps[view.name], view.camera, dets, b.reference_sample, b.inner_fraction) if dets else []
            for view, dets in items
        ]

    def estimate(self, frame: Frame, view: CameraView, detections: Sequence[Detection2D]) -> list[BoxDepth]:
        return self.estimate_views(frame, [(view, detections)])[0]


@dataclass
class _Decoded:
    frame: Optional[Frame]
    images: Optional[FrameImages]
    views: list[CameraView]
    prepared: list[Optional[list[Letterboxed]]]
    points: Optional[np.ndarray]
    seconds: float
    error: Optional[str] = None


class BatchedModelStage:
    """Detector + dense depth network + lift over frames, ``batch`` frames per model call."""

    def __init__(
        self,
        load_frame: Callable[[FrameKey], Frame],
        detector: YoloDetector,
        depth: DenseDepthBackend,
        fusion: FusionParams,
        batch: int = 8,
        decode_workers: int = 2,
    ) -> None:
        if batch < 1 or decode_workers < 1:
            raise ValueError(f"batch and decode_workers must be >= 1, got {batch}, {decode_workers}")
        self.load_frame, self.detector, self.depth, self.fusion = load_frame, detector, depth, fusion
        self.batch, self.decode_workers = int(batch), int(decode_workers)
        detector.batch = self.batch * len(detector.cameras)  # one detector pass per batch of frames
        self.seconds = StageSeconds()

    def _decode(self, key: FrameKey) -> _Decoded:
        t0 = time.perf_counter()
        try:
            frame = self.load_frame(key)
            images = FrameImages(key.frame_token)
            views = [frame.camera(c) for c in self.detector.cameras]
            prepared: list[Optional[list[Letterboxed]]] = []
            for v in views:
                bgr = images.bgr(v)
                prepared.append(self.detector.prepare(bgr) if self.detector.letterbox_in_workers else None)
            points = frame.lidar.load() if frame.lidar is not None else None
        except (FrameError, KeyError) as exc:
            return _Decoded(None, None, [], [], None, time.perf_counter() - t0, str(exc))
        return _Decoded(frame, images, views, prepared, points, time.perf_counter() - t0)

    def _run_batch(self, keys: list[FrameKey], items: list[_Decoded]) -> list[LabelledFrame]:
        det, s = self.detector, self.seconds
        out = [LabelledFrame(k, error=d.error) for k, d in zip(keys, items)]
        # detect: every image of the batch in one pass per TTA scale
        t0 = time.perf_counter()
        jobs = [(i, j) for i, d in enumerate(items) if d.error is None for j in range(len(d.views))]
        prepared = []
        for i, j in jobs:
            p = items[i].prepared[j]
            images = items[i].images
            assert images is not None
            prepared.append(p if p is not None else det.prepare(images.bgr(items[i].views[j])))
        raws = det.detect_prepared(prepared)
        per_frame: dict[int, list[tuple[CameraView, list[Detection2D]]]] = {}
        for (i, j), raw in zip(jobs, raws):
            view = items[i].views[j]
            per_frame.setdefault(i, []).append((view, det.detections(view.name, raw)))
        t1 = time.perf_counter()
        # depth: the camera images with boxes, batched (same image size per call)
        wanted = [(i, view) for i, cams in per_frame.items() for view, dets in cams if dets]
        maps: dict[int, dict[str, DepthMap]] = {}
        by_shape: dict[tuple[int, int], list[tuple[int, CameraView]]] = {}
        for i, view in wanted:
            by_shape.setdefault((view.camera.height_px, view.camera.width_px), []).append((i, view))
        step = max(1, self.batch)
        for group in by_shape.values():
            for start in range(0, len(group), step):
                chunk = group[start : start + step]
                rgbs = []
                for i, view in chunk:
                    images = items[i].images
                    assert images is not None
                    rgbs.append(images.rgb(view))
                for (i, view), m in zip(chunk, self.depth.predict_maps(rgbs, [v for _, v in chunk])):
                    maps.setdefault(i, {})[view.name] = m
        t2 = time.perf_counter()
        # lift, per frame, with its maps
        for i, cams in per_frame.items():
            d = items[i]
            assert d.frame is not None
            dets = [x for _, ds in cams for x in ds]
            out[i].detections = dets
            try:
                out[i].elements = lift_frame(d.frame, dets, _MapsOfFrame(self.depth, maps.get(i, {})), self.fusion, d.points)
            except FrameError as exc:
                out[i].error = str(exc)
        t3 = time.perf_counter()
        s.detect += t1 - t0
        s.depth += t2 - t1
        s.lift += t3 - t2
        return out

    def run(self, keys: Iterable[FrameKey]) -> Iterator[LabelledFrame]:
        """Each frame's result, in the order of ``keys``; at most a few batches are decoded ahead."""
        ahead = self.batch * (self.decode_workers + 1)
        with ThreadPoolExecutor(max_workers=self.decode_workers, thread_name_prefix="te-decode") as pool:
            window: deque[tuple[FrameKey, Future]] = deque()
            it = iter(keys)
            done = False
            while True:
                while not done and len(window) < ahead:
                    k = next(it, None)
                    if k is None:
                        done = True
                        break
                    window.append((k, pool.submit(self._decode, k)))
                if not window:
                    return
                batch_keys, batch_items = [], []
                t0 = time.perf_counter()
                while window and len(batch_keys) < self.batch:
                    k, fut = window.popleft()
                    batch_keys.append(k)
                    batch_items.append(fut.result())
                self.seconds.wait += time.perf_counter() - t0
                self.seconds.decode += sum(d.seconds for d in batch_items)
                yield from self._run_batch(batch_keys, batch_items)
