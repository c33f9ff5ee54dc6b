"""``te-label detect``: a dataset's camera images through the detector, streamed to a boxes file.

Pipeline: the main thread walks the frames in their stable order and keeps a bounded window of
frames whose images are being decoded by a worker pool (threads: OpenCV's decoder and resize
release the GIL) while it runs the model on the images already decoded, ``batch`` at a time (one
call per batch, so a GPU sees real batches). On CUDA the workers also letterbox each image to the
network's input size, so the thread feeding the GPU does no image work; on the CPU the letterbox
stays in the model's thread (``detector.letterbox_in_workers``). Frames are written in order as
soon as they are done, so memory is bounded by the window (``queue_size`` frames) and one batch,
whatever the dataset size. A frame whose image is missing or undecodable gets an error row naming the frame and the
file; the other frames are detected.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

from te_label.foundation.errors import FrameError, StrictModeError
from te_label.foundation.records import FrameKey
from te_label.foundation.records.classes import TE_CLASSES


@dataclass
class DetectSummary:
    frames: int = 0
    images: int = 0
    boxes: int = 0
    frames_with_errors: int = 0
    errors: list[str] = field(default_factory=list)
    elapsed_s: float = 0.0
    model_s: float = 0.0  # time in the model (the main thread)
    wait_s: float = 0.0  # time the model waited for decoded images
    per_class: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {
            "frames": self.frames,
            "images": self.images,
            "boxes": self.boxes,
            "frames_with_errors": self.frames_with_errors,
            "errors": self.errors[:100],
            "elapsed_s": round(self.elapsed_s, 3),
            "model_s": round(self.model_s, 3),
            "wait_for_decode_s": round(self.wait_s, 3),
            "images_per_s": round(self.images / self.elapsed_s, 3) if self.elapsed_s > 0 else None,
            "boxes_per_class": self.per_class,
        }


def error_message(exc: FrameError) -> str:
    """The error without its leading ``frame <token>: `` (the row names the frame)."""
    text = str(exc)
    prefix = f"frame {exc.frame_token}: "
    return text[len(prefix) :] if text.startswith(prefix) else text


def rows_for(token: str, camera: str, raw, error: Optional[str] = None) -> list[dict]:
    """Boxes-file rows of one camera image: one per box, one null row when none, or an error row."""
    null = {
        "frame_token": token,
        "camera": camera,
        "x_min": None,
        "y_min": None,
        "x_max": None,
        "y_max": None,
        "class_id": None,
        "class_name": None,
        "score": None,
        "te_id": None,
        "error": None,
    }
    if error is not None:
        return [dict(null, error=error)]
    if raw is None or not len(raw):
        return [null]
    out = []
    for i in range(len(raw)):
        x1, y1, x2, y2 = (round(float(v), 2) for v in raw.xyxy[i])
        cid = int(raw.class_ids[i])
        out.append(
            {
                "frame_token": token,
                "camera": camera,
                "x_min": x1,
                "y_min": y1,
                "x_max": x2,
                "y_max": y2,
                "class_id": cid,
                "class_name": TE_CLASSES[cid].name,
                "score": round(float(raw.scores[i]), 5),
                "te_id": f"{camera}:{i}",
                "error": None,
            }
        )
    return out


class _Pending:
    """A frame in flight: its decode futures (one per camera), then its results."""

    __slots__ = ("key", "cameras", "futures", "error", "results", "left")

    def __init__(self, key: FrameKey) -> None:
        self.key = key
        self.cameras: list[str] = []
        self.futures: list[Future] = []
        self.error: Optional[tuple[str, str]] = None  # (camera, message)
        self.results: dict[str, object] = {}
        self.left = 0


def detect_frames(
    adapter,
    keys: Sequence[FrameKey],
    detector,
    write: Callable[[list[dict]], None],
    decode: Optional[Callable] = None,
    queue_size: Optional[int] = None,
    strict: bool = False,
    progress: Optional[Callable[[int], None]] = None,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
) -> DetectSummary:
    """Detect every frame of ``keys`` and hand its rows to ``write``, in frame order."""
    from te_label.stages.detect.yolo import decode_bgr

    decode = decode or decode_bgr
    batch = detector.batch
    window = max(int(queue_size or 0), 2 * batch, 2 * detector.decode_workers)
    summary = DetectSummary()
    t0 = time.perf_counter()
    inflight: deque[_Pending] = deque()  # submitted, in order
    ready: list[tuple[_Pending, str, object]] = []  # decoded (on CUDA: letterboxed) images awaiting the model
    done_queue: deque[_Pending] = deque()  # in order; written when complete
    key_iter = iter(keys)

    letterbox_in_workers = getattr(detector, "letterbox_in_workers", True)

    def load(view, token: str):  # in a decode worker
        image = decode(view, token)
        return detector.prepare(image) if letterbox_in_workers else image

    def submit(pool: ThreadPoolExecutor) -> bool:
        key = next(key_iter, None)
        if key is None:
            return False
        p = _Pending(key)
        try:
            frame = adapter.load_frame(key)
            views = [frame.camera(c) for c in detector.cameras]
        except FrameError as exc:
            p.error = ("", error_message(exc))
            views = []
        except KeyError as exc:
            p.error = ("", str(exc.args[0]))
            views = []
        for v in views:
            p.cameras.append(v.name)
            p.futures.append(pool.submit(load, v, key.frame_token))
        inflight.append(p)
        done_queue.append(p)
        return True

    def run_model(items: list[tuple[_Pending, str, object]]) -> None:
        tm = time.perf_counter()
        prepared = [p if letterbox_in_workers else detector.prepare(p) for _, _, p in items]
        raws = detector.detect_prepared(prepared)
        summary.model_s += time.perf_counter() - tm
        summary.images += len(items)
        for (p, cam, _), raw in zip(items, raws):
            p.results[cam] = raw
            p.left -= 1

    def flush() -> None:
        while done_queue and done_queue[0] not in inflight and done_queue[0].left == 0:
            p = done_queue.popleft()
            token = p.key.frame_token
            rows: list[dict] = []
            if p.error is not None:
                cam, msg = p.error
                summary.frames_with_errors += 1
                summary.errors.append(f"frame {token}: {msg}")
                log(f"error: frame {token}: {msg}")
                if strict:
                    raise StrictModeError(f"--strict: frame {token}: {msg}")
                rows = rows_for(token, cam or (detector.cameras[0] if detector.cameras else ""), None, msg)
            else:
                for cam in p.cameras:
                    raw = p.results.get(cam)
                    rows.extend(rows_for(token, cam, raw))
                    summary.boxes += len(raw) if raw is not None else 0
                    if raw is not None:
                        for c in raw.class_ids:
                            name = TE_CLASSES[int(c)].name
                            summary.per_class[name] = summary.per_class.get(name, 0) + 1
            write(rows)
            summary.frames += 1
            if progress:
                progress(1)

    with ThreadPoolExecutor(max_workers=detector.decode_workers, thread_name_prefix="te-decode") as pool:
        try:
            while len(inflight) < window and submit(pool):
                pass
            while inflight:
                p = inflight.popleft()
                tw = time.perf_counter()
                images = []
                for cam, fut in zip(p.cameras, p.futures):
                    try:
                        images.append((cam, fut.result()))
                    except FrameError as exc:
                        if p.error is None:
                            p.error = (cam, error_message(exc))
                summary.wait_s += time.perf_counter() - tw
                p.futures = []
                submit(pool)  # keep the window full while the model runs
                if p.error is None:
                    p.left = len(images)
                    ready.extend((p, cam, im) for cam, im in images)
                while len(ready) >= batch:
                    run_model(ready[:batch])
                    del ready[:batch]
                flush()
            if ready:
                run_model(ready)
                ready.clear()
            flush()
        except BaseException:
            for q in inflight:
                for f in q.futures:
                    f.cancel()
            raise
    summary.elapsed_s = time.perf_counter() - t0
    return summary
