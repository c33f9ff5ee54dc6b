"""OpenLane-V2 per-frame info JSON as a source of 2D TE boxes for nuScenes frames.

Layout: ``{root}/{split}/{segment_id}/info/{timestamp}.json`` where ``timestamp`` is the
CAM_FRONT timestamp in microseconds (subset_B). A frame is joined by that timestamp and
checked against ``meta_data.source_id`` (the nuScenes scene token). ``points`` are
``[[x1, y1], [x2, y2]]`` in front-image pixels; ``attribute`` is the TE class id.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from te_label.foundation.errors import DatasetError, FrameError
from te_label.foundation.records import Box2D, Detection2D, Frame, UnknownClassError, te_class
from te_label.io.datasets.openlanev2_info import read_info as read_info_json
from te_label.stages.detect import validated


class OpenLaneV2Boxes:
    name = "openlanev2"

    def __init__(self, root: str | Path, camera: str = "CAM_FRONT", **_: object) -> None:
        self.root = Path(root).expanduser().resolve()
        if not self.root.is_dir():
            raise DatasetError(f"OpenLane-V2 folder does not exist: {self.root}")
        self.camera = camera
        self.cameras = (camera,)
        self._index: dict[int, list[Path]] = {}
        for path in self.root.rglob("info/*.json"):
            try:
                ts = int(path.stem)
            except ValueError:
                continue
            self._index.setdefault(ts, []).append(path)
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
        elements = info.get("annotation", {}).get("traffic_element", [])
        out, where = [], []
        for i, te in enumerate(elements):
            try:
                (x1, y1), (x2, y2) = te["points"]
                class_id = te["attribute"]
                te_class(class_id)
            except UnknownClassError as exc:
                raise FrameError(token, f"traffic_element {i} (id {te.get('id')!r}): {exc}", path, "boxes") from None
            except (KeyError, TypeError, ValueError):
                raise FrameError(token, f"traffic_element {i} is malformed: {te!r}", path, "boxes") from None
            box = Box2D(float(min(x1, x2)), float(min(y1, y2)), float(max(x1, x2)), float(max(y1, y2)))
            out.append(Detection2D(self.camera, box, int(class_id), 1.0, str(te.get("id", i))))
            where.append(f"traffic_element {i} (id {te.get('id')!r})")
        return validated(frame, out, path, where)
