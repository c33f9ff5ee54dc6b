"""Which files of an OpenLane-V2 root are frames, and what their annotation is (one place for the rules).

The layout is the devkit's (github.com/OpenDriveLab/OpenLane-V2, ``data/README.md``, "Hierarchy"):
``<root>/<split>/<segment_id>/info/<timestamp>.json`` (the "OpenLane-V2" download: meta data and
the ``lane_centerline`` / ``traffic_element`` / ``topology_lclc`` / ``topology_lcte`` annotation)
and, beside it, ``<timestamp>-ls.json`` (the "Map Element Bucket" download, read by
``openlanev2/lanesegment/preprocessing/collect.py``: the same meta data with an annotation of
``lane_segment`` / ``traffic_element`` / ``area`` / ``topology_lsls`` / ``topology_lste``).

Rules decided here:

- a frame is a ``<timestamp>.json``; its ``-ls.json`` twin is the same frame, not another one.
  A frame with only the ``-ls.json`` (a Map-Element-Bucket-only download, as the 2024 challenge
  users fetch it) is read from that file.
- ``annotation`` absent (the test split): the frame is not annotated (``annotation_of`` gives
  None); both collect.py files skip such frames (``if 'annotation' not in frame: continue``).
  It is not the same as an annotation with no element.
- from a ``-ls.json`` annotation te-label reads ``traffic_element`` as is, each ``lane_segment``'s
  ``centerline`` (with ``id`` and ``is_intersection_or_connector``) as a lane centerline,
  ``topology_lsls`` as ``topology_lclc`` and ``topology_lste`` as ``topology_lcte`` (the README
  gives them the same form: adjacency among lane segments, and lane segments x traffic
  elements). Lane lines, their types and ``area`` (crossings, road boundaries) are not read, nor
  is ``sdmap.json``.
- a traffic element's kind is its ``category`` where the file has one: ``data/README.md`` lines
  152-154 (and 213-215 for the Map Element Bucket) give each ``traffic_element`` an ``'category':
  <int> -- 1: 'traffic_light', 2: 'road_sign'`` beside its ``attribute``, and
  ``openlanev2/centerline/dataset/frame.py`` line 184 returns elements as ``{'id', 'category',
  'attribute', 'points'}``. So an ``attribute`` 0 (``unknown``) element can be either; without
  ``category`` (files that lack it, predictions: the devkit's ``check.py`` does not require it) the
  kind is the attribute's (0-3 lights, 4-12 signs). ``category`` is taken as given for every
  attribute; a value other than 1 or 2 is malformed (``element_kind``).
- subsets: both share ``train``/``val``/``test``; the devkit's ``data_dict_subset_A.json`` and
  ``data_dict_subset_B.json`` hold segments 00000-00699 / 10000-10149 / 20000-20149 (subset_A,
  Argoverse 2) and 01000-01699 / 11000-11149 / 21000-21149 (subset_B, nuScenes).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional

from te_label.foundation.records import KIND_OF_CATEGORY

LS_SUFFIX = "-ls"
SUBSET_RANGES = {
    "A": ((0, 699), (10000, 10149), (20000, 20149)),
    "B": ((1000, 1699), (11000, 11149), (21000, 21149)),
}


@dataclass(frozen=True)
class InfoFile:
    split: str
    segment: str
    timestamp: int  # as in the file name (subset_A: ns, subset_B: us)
    path: Path  # <ts>.json, or <ts>-ls.json when the frame has only that
    map_element_bucket: bool  # path is the -ls.json

    @property
    def root(self) -> Path:
        return self.path.parents[3]


def subset_of(segment: str) -> Optional[str]:
    """``A`` or ``B`` by the official segment-id ranges, None for an id outside them."""
    try:
        n = int(segment)
    except ValueError:
        return None
    for name, ranges in SUBSET_RANGES.items():
        if any(lo <= n <= hi for lo, hi in ranges):
            return name
    return None


def _stem(path: Path) -> tuple[Optional[int], bool]:
    stem = path.stem
    ls = stem.endswith(LS_SUFFIX)
    if ls:
        stem = stem[: -len(LS_SUFFIX)]
    try:
        return int(stem), ls
    except ValueError:
        return None, ls


def info_files(root: Path) -> Iterator[InfoFile]:
    """The frames under ``root`` (any depth above the split folders), one per timestamp and segment."""
    found: dict[tuple[Path, int], tuple[Path, bool]] = {}
    for path in root.rglob("info/*.json"):
        if len(path.relative_to(root).parts) < 4:
            continue
        ts, ls = _stem(path)
        if ts is None:
            continue
        key = (path.parent, ts)
        if key not in found or found[key][1]:  # the <ts>.json wins over its -ls.json twin
            found[key] = (path, ls)
    for (_folder, ts), (path, ls) in sorted(found.items(), key=lambda kv: (str(kv[0][0]), kv[0][1])):
        yield InfoFile(path.parts[-4], path.parts[-3], ts, path, ls)


def is_map_element_bucket(path: Path | str) -> bool:
    return Path(path).stem.endswith(LS_SUFFIX)


def annotation_of(info: Mapping[str, Any], path: Path | str) -> Optional[dict]:
    """The frame's annotation in the ``<timestamp>.json`` form, None when the file has none."""
    ann = info.get("annotation")
    if ann is None:
        return None
    if not is_map_element_bucket(path) or not isinstance(ann, Mapping):
        return ann
    lanes = []
    for ls in ann.get("lane_segment") or []:
        if isinstance(ls, Mapping):
            lanes.append(
                {
                    "id": ls.get("id"),
                    "points": ls.get("centerline"),
                    "is_intersection_or_connector": ls.get("is_intersection_or_connector", False),
                }
            )
        else:
            lanes.append(ls)  # malformed: the reader names it
    return {
        "lane_centerline": lanes,
        "traffic_element": ann.get("traffic_element") or [],
        "topology_lclc": ann.get("topology_lsls"),
        "topology_lcte": ann.get("topology_lste"),
    }


class CategoryError(ValueError):
    pass


def element_kind(te: Mapping[str, Any]) -> Optional[str]:
    """A traffic element's kind from its ``category`` (1 traffic_light, 2 road_sign); None when it has none.

    CategoryError for a ``category`` that is not 1 or 2 (a bool, a string, 0, 3).
    """
    category = te.get("category")
    if category is None:
        return None
    if isinstance(category, bool) or not isinstance(category, (int, float)) or category not in KIND_OF_CATEGORY:
        raise CategoryError(f"category {category!r} is not 1 (traffic_light) or 2 (road_sign)")
    return KIND_OF_CATEGORY[int(category)]
