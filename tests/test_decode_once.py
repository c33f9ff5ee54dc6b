"""Decode once: with the detector and a dense depth network, each camera image is read once per frame.

Reads are counted with a Python audit hook on ``open`` (every read of the file, by PIL, OpenCV's
bytes or a plain open, goes through it), not by replacing any reader. The models are real: the
built-in detector and a small random Depth Anything saved to a local folder.
"""

import sys
from collections import Counter
from pathlib import Path

import numpy as np
import test_depth_support  # noqa: F401  (offline environment first)
from test_depth_networks import ForwardCounter
from test_depth_support import build_tiny_depth_anything

from te_label.io.datasets.images import FrameImages
from te_label.io.datasets.nuscenes import NuScenesAdapter
from te_label.pipeline.labeller import FrameLabeller
from te_label.pipeline.timers import StageTimers
from te_label.stages.depth import open_depth_backend
from te_label.stages.detect import open_box_source
from te_label.stages.lift import FusionParams, lift_frame


class OpenCounter:
    """Counts opens of the watched files (an audit hook cannot be removed, so it is switched off instead)."""

    def __init__(self) -> None:
        self.watch: set[str] = set()
        self.counts: Counter = Counter()
        self.on = False
        sys.addaudithook(self._hook)

    def _hook(self, event: str, args: tuple) -> None:
        if self.on and event == "open" and isinstance(args[0], (str, Path)):
            p = str(Path(args[0]).resolve())
            if p in self.watch:
                self.counts[p] += 1


def test_detector_and_depth_network_read_each_image_once(sample6, tmp_path):
    adapter = NuScenesAdapter(sample6 / "nuscenes")
    detector = open_box_source("detector", "te-label-sample", cameras=adapter.cameras, imgsz=640, conf=0.05)
    depth = open_depth_backend("depth-anything", model=str(build_tiny_depth_anything(tmp_path / "da")))
    forwards = ForwardCounter(depth.model)
    labeller = FrameLabeller(adapter, detector, depth, FusionParams(), StageTimers())
    opens = OpenCounter()
    frames_with_boxes = 0
    for key in adapter.frame_keys():
        frame = adapter.load_frame(key)
        opens.watch = {str(Path(v.image_path).resolve()) for v in frame.cameras}
        opens.counts.clear()
        before = forwards.n
        opens.on = True
        record = labeller(key)
        opens.on = False
        assert record.status == "ok", record.error
        # one read per camera image of the frame, whatever reads it (detector, image check, depth)
        assert dict(opens.counts) == {p: 1 for p in opens.watch}, key.frame_token
        if record.num_tes:
            frames_with_boxes += 1
            assert forwards.n - before == 1  # the depth network ran, on the shared array, in one batch
            assert all(te.reference_source == "depth-anything" for te in record.tes)
        else:
            assert forwards.n == before
    assert frames_with_boxes >= 3


def test_the_shared_images_give_the_same_lift_as_reading_them_again(sample6, tmp_path):
    adapter = NuScenesAdapter(sample6 / "nuscenes")
    detector = open_box_source("detector", "te-label-sample", cameras=adapter.cameras, imgsz=640, conf=0.05)
    depth = open_depth_backend("depth-anything", model=str(build_tiny_depth_anything(tmp_path / "da")))
    compared = 0
    for key in adapter.frame_keys():
        frame = adapter.load_frame(key)
        images = FrameImages(key.frame_token)
        dets = detector.boxes_for(frame, images=images)
        assert images.decodes == len(detector.cameras)
        if not dets:
            continue
        points = frame.lidar.load()
        shared = lift_frame(frame, dets, depth, FusionParams(), points, images)
        assert images.decodes == len(detector.cameras)  # the depth network decoded nothing more
        alone = lift_frame(frame, dets, depth, FusionParams(), points)  # the backend reads the image itself
        assert shared == alone
        assert np.isfinite([te.reference_depth_m for te in shared]).all()
        compared += 1
    assert compared >= 3


def test_boxes_file_and_depth_network_read_once_and_a_cached_relift_does_not_decode(sample6, tmp_path):
    """Boxes from OpenLane-V2 (no detector): the depth input is decoded once; with cached maps only the check reads."""
    adapter = NuScenesAdapter(sample6 / "nuscenes")
    boxes = open_box_source("openlanev2", str(sample6 / "openlanev2"))
    depth = open_depth_backend(
        "depth-anything", model=str(build_tiny_depth_anything(tmp_path / "da")), cache_dir=str(tmp_path / "c")
    )
    forwards = ForwardCounter(depth.model)
    labeller = FrameLabeller(adapter, boxes, depth, FusionParams(), StageTimers())
    opens = OpenCounter()
    records = {}
    for attempt in ("fill", "cached"):
        before = forwards.n
        for key in adapter.frame_keys():
            frame = adapter.load_frame(key)
            opens.watch = {str(Path(v.image_path).resolve()) for v in frame.cameras}
            opens.counts.clear()
            opens.on = True
            record = labeller(key)
            opens.on = False
            if record.status == "ok":
                assert dict(opens.counts) == {p: 1 for p in opens.watch}, (attempt, key.frame_token)
            records.setdefault(key.frame_token, []).append(record)
        ran = forwards.n - before
        assert ran >= 3 if attempt == "fill" else ran == 0
    assert all(a == b for a, b in records.values())  # the cached lift equals the one that filled the cache
