"""Sources of 2D traffic-element boxes: annotations (OpenLane-V2), plain boxes files, detectors.

A box source answers, per frame, the list of ``Detection2D`` in its cameras, or ``None`` when
it has no entry for the frame ("no annotation", which is not the same as "no TE").
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Optional, Protocol

from te_label.foundation.errors import ConfigError, FrameError
from te_label.foundation.records import BoxError, Detection2D

if TYPE_CHECKING:
    from te_label.foundation.records import Detection2D, Frame


class BoxSource(Protocol):
    name: str
    cameras: tuple[str, ...]  # cameras the source labels

    def boxes_for(self, frame: "Frame") -> Optional[list["Detection2D"]]: ...


def validated(frame: "Frame", detections: list["Detection2D"], path: object, where: list[str]) -> list["Detection2D"]:
    """Detections with boxes clipped to their image; FrameError naming ``path`` when one is bad.

    ``where[i]`` says where detection i comes from (e.g. "traffic_element 3", "row 17").
    """
    out = []
    for det, w in zip(detections, where):
        try:
            view = frame.camera(det.camera)
        except KeyError as exc:
            raise FrameError(frame.key.frame_token, f"{w}: {exc.args[0]}", path, "boxes") from None
        try:
            box = det.box.validated(view.camera.width_px, view.camera.height_px)
        except BoxError as exc:
            raise FrameError(frame.key.frame_token, f"{w}: {det.camera} {exc}", path, "boxes") from None
        out.append(dataclasses.replace(det, box=box))  # every other field (kind, skip_reason) as the source gave it
    return out


def open_box_source(kind: str, path: str, **options) -> BoxSource:
    # each source is imported when asked for: the detector imports Ultralytics and torch (the
    # `models` extra), and the box sources import this module for ``validated``
    if kind == "openlanev2":
        from te_label.stages.detect.openlanev2 import OpenLaneV2Boxes

        return OpenLaneV2Boxes(path, **options)
    if kind == "detector":
        from te_label.stages.detect.yolo import YoloDetector

        return YoloDetector(path, **options)
    if kind == "boxes":
        from te_label.stages.detect.boxes_file import BoxesFile

        return BoxesFile(path, **options)
    raise ConfigError(f"unknown box source {kind!r} (known: openlanev2, boxes, detector)")
