"""OpenLane-V2 per-frame info JSON as a source of 2D TE boxes for nuScenes frames.

Layout: ``{root}/{split}/{segment_id}/info/{timestamp}.json`` where ``timestamp`` is the
CAM_FRONT timestamp in microseconds (subset_B). A frame is joined by that timestamp and
checked against ``meta_data.source_id`` (the nuScenes scene token). ``points`` are
``[[x1, y1], [x2, y2]]`` in front-image pixels; ``attribute`` is the TE class id; ``category``
(1 traffic_light, 2 road_sign), where an element has it, is its kind (``Detection2D.kind``): an
``unknown`` (attribute 0) sign is lifted as a sign. Without ``category`` the kind is the class's
(``te_label.io.datasets.openlanev2_files``, ``element_kind``).

An info file without ``annotation`` (the test split) gives None: the frame is ``no_annotation``,
not a frame without TEs. ``<timestamp>-ls.json`` (Map Element Bucket) files are the same frames
as their ``<timestamp>.json`` and are read only where that file is absent
(``te_label.io.datasets.openlanev2_files``).

A ground-truth box of zero area, not finite, or more than 1 px outside the image stays in the
annotation (``eval-detect`` uses it as given, like the devkit) but cannot be lifted: it comes back
with ``skip_reason`` (``box_zero_area``, ``box_not_finite``, ``box_outside_image``) and the frame's
row lists it under ``unlifted`` with that reason; the frame's other elements go through.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from te_label.foundation.errors import DatasetError, FrameError
from te_label.foundation.records import Box2D, BoxError, Detection2D, Frame, UnknownClassError, te_class
from te_label.io.datasets.openlanev2_files import CategoryError, annotation_of, element_kind, info_files
from te_label.io.datasets.openlanev2_info import read_info as read_info_json


class OpenLaneV2Boxes:
    name = "openlanev2"

    def __init__(self, root: str | Path, camera: str = "CAM_FRONT", **_: object) -> None:
        self.root = Path(root).expanduser().resolve()
        if not self.root.is_dir():
            raise DatasetError(f"OpenLane-V2 folder does not exist: {self.root}")
        self.camera = camera
        self.cameras = (camera,)
        self._index: dict[int, list[Path]] = {}
        for f in info_files(self.root):
            self._index.setdefault(f.timestamp, []).append(f.path)
        if not self._index:
            raise DatasetError(f"no OpenLane-V2 info files (<split>/<segment>/info/<timestamp>.json) under {self.root}")

    def __len__(self) -> int:
        return sum(len(v) for v in self._index.values())

    def read_info(self, frame: Frame) -> Optional[tuple[Path, dict]]:
        """The info JSON joined to a frame (by CAM_FRONT timestamp, checked against the scene token), or None."""
        own = frame.metadata.get("openlanev2.info_path")  # frames of the OpenLane-V2 adapter name their file
        if own:
            path = Path(own)
            return path, read_info_json(path, frame.key.frame_token, "boxes")
        ts = frame.camera(self.camera).timestamp_us
        for path in self._index.get(ts, []):
            info = read_info_json(path, frame.key.frame_token, "boxes")
            source_id = str(info.get("meta_data", {}).get("source_id", ""))
            if not source_id or source_id == frame.key.scene_token:
                return path, info
        return None

    def boxes_for(self, frame: Frame) -> Optional[list[Detection2D]]:
        found = self.read_info(frame)
        if found is None:
            return None
        path, info = found
        token = frame.key.frame_token
        annotation = annotation_of(info, path)
        if annotation is None:
            return None  # not annotated (the devkit skips such frames)
        elements = (annotation.get("traffic_element") or []) if isinstance(annotation, dict) else None
        if not isinstance(elements, list):
            raise FrameError(token, "OpenLane-V2 annotation.traffic_element is not a list", path, "boxes")
        try:
            view = frame.camera(self.camera)
        except KeyError as exc:
            raise FrameError(token, f"OpenLane-V2 boxes: {exc.args[0]}", path, "boxes") from None
        width, height = view.camera.width_px, view.camera.height_px
        out = []
        for i, te in enumerate(elements):
            where = f"traffic_element {i} (id {te.get('id') if isinstance(te, dict) else None!r})"
            try:
                (x1, y1), (x2, y2) = te["points"]
                class_id = te["attribute"]
                te_class(class_id)
                kind = element_kind(te)
                x1, y1, x2, y2 = float(x1), float(y1), float(x2), float(y2)
            except (UnknownClassError, CategoryError) as exc:
                raise FrameError(token, f"{where}: {exc}", path, "boxes") from None
            except (KeyError, TypeError, ValueError):
                raise FrameError(token, f"{where} is malformed: {te!r}", path, "boxes") from None
            raw = Box2D(min(x1, x2), min(y1, y2), max(x1, x2), max(y1, y2))
            te_id = str(te.get("id", i))
            try:
                box, reason = raw.validated(width, height), None
            except BoxError as exc:
                box, reason = raw, _reason(str(exc))
            out.append(Detection2D(self.camera, box, int(class_id), 1.0, te_id, skip_reason=reason, kind=kind))
        return out

    def truth_for(self, frame: Frame) -> Optional[list[tuple[int, tuple[float, float, float, float], str]]]:
        """The frame's ground truth for evaluation, as given: (attribute, (x1, y1, x2, y2), id), None when not annotated.

        The corners are the file's ``points`` unchanged (not reordered, not clipped), as the devkit's
        evaluation uses them (``collect.py`` stores them, ``iou_distance`` reads them as they are).
        """
        found = self.read_info(frame)
        if found is None:
            return None
        path, info = found
        annotation = annotation_of(info, path)
        if annotation is None:
            return None
        out = []
        for i, te in enumerate((annotation.get("traffic_element") or []) if isinstance(annotation, dict) else []):
            try:
                (x1, y1), (x2, y2) = te["points"]
                class_id = te_class(te["attribute"]).class_id
                out.append((class_id, (float(x1), float(y1), float(x2), float(y2)), str(te.get("id", i))))
            except UnknownClassError as exc:
                raise FrameError(frame.key.frame_token, f"traffic_element {i}: {exc}", path, "boxes") from None
            except (KeyError, TypeError, ValueError):
                raise FrameError(frame.key.frame_token, f"traffic_element {i} is malformed: {te!r}", path, "boxes") from None
        return out


def _reason(message: str) -> str:
    if "zero area" in message:
        return "box_zero_area"
    if "not finite" in message:
        return "box_not_finite"
    return "box_outside_image"
