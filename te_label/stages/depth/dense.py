"""Dense depth networks: the typed ``DepthMap`` at the model border, per-box sampling, a disk cache.

A network backend turns one camera image into a ``DepthMap``: the network's output grid as it
came out (not upsampled; it covers the whole image), what it holds (z-depth or ray length,
metric or relative), and the size of the image it refers to. Everything after that is numpy.

Per box the map is sampled twice: bilinearly at the box center
``(u, v)`` (the method's reference ``D(u, v)``) and as the median over the map cells that
overlap the inner box (the box shrunk to ``inner_fraction`` of its width and height around its
center; a statistic that a single bad pixel or the background at the box border does not move). Which of the two is the
fusion reference is ``reference_sample`` (``center`` by default). Ray-length maps are turned into
z-depth per pixel before sampling statistics.

Pixel convention: image coordinates are continuous, ``(0, 0)`` the top-left corner of the image;
map cell ``j`` covers image columns ``[j W / w, (j + 1) W / w)`` and its value sits at the cell
center.

Cache: with ``cache_dir`` set, each map is written once as float16 (``np.savez_compressed``) to
``cache_dir/<dataset>/<model_key>/<frame_token>.<camera>.npz`` and read back on the next lift,
so re-lifting with another fusion rule does not run the network. The map used for sampling is the
float16-rounded one in both cases, so a lift from the cache equals the lift that filled it.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np

from te_label.foundation.errors import ConfigError, FrameError
from te_label.io.datasets.images import FrameImages
from te_label.stages.depth import BoxDepth

if TYPE_CHECKING:
    from te_label.foundation.geometry import PinholeCamera
    from te_label.foundation.records import Box2D, CameraView, Detection2D, Frame

REFERENCE_SAMPLES = ("center", "box-median")
FLOAT16_MAX_M = 65000.0
CACHE_FORMAT = 1


@dataclass(frozen=True, eq=False)
class DepthMap:
    """A network's depth map of one camera image, on the network's own grid."""

    depth_m: np.ndarray  # (h, w) float32; metres when is_metric
    is_z_depth: bool  # False: ray length from the camera center
    is_metric: bool
    source_width_px: int  # size of the camera image the map covers
    source_height_px: int

    def __post_init__(self) -> None:
        d = np.asarray(self.depth_m, dtype=np.float32)
        if d.ndim != 2 or d.shape[0] < 1 or d.shape[1] < 1:
            raise ValueError(f"a depth map must be a non-empty 2D array, got shape {d.shape}")
        object.__setattr__(self, "depth_m", d)

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth_m.shape  # type: ignore[return-value]

    def _scale(self) -> tuple[float, float]:
        h, w = self.shape
        return w / self.source_width_px, h / self.source_height_px

    def to_map_coords(self, uv_px: np.ndarray) -> np.ndarray:
        """Image pixels (N, 2) to continuous map indices (column, row) of cell centers."""
        sx, sy = self._scale()
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        return np.stack([uv[:, 0] * sx - 0.5, uv[:, 1] * sy - 0.5], axis=1)

    def sample(self, uv_px: np.ndarray) -> np.ndarray:
        """Bilinear map values at image pixels (N, 2), clamped at the map border (as stored)."""
        h, w = self.shape
        xy = self.to_map_coords(uv_px)
        x = np.clip(xy[:, 0], 0.0, w - 1.0)
        y = np.clip(xy[:, 1], 0.0, h - 1.0)
        x0 = np.minimum(np.floor(x).astype(np.int64), w - 1)
        y0 = np.minimum(np.floor(y).astype(np.int64), h - 1)
        x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
        fx, fy = x - x0, y - y0
        d = self.depth_m.astype(np.float64)
        top = d[y0, x0] * (1 - fx) + d[y0, x1] * fx
        bottom = d[y1, x0] * (1 - fx) + d[y1, x1] * fx
        return top * (1 - fy) + bottom * fy

    def cell_centers_px(self, cols: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Image pixels of map cells (N, 2)."""
        sx, sy = self._scale()
        return np.stack([(np.asarray(cols) + 0.5) / sx, (np.asarray(rows) + 0.5) / sy], axis=1)

    def sample_z(self, uv_px: np.ndarray, camera: "PinholeCamera") -> np.ndarray:
        """Bilinear samples as z-depth: ray lengths are multiplied by the ray's z component."""
        values = self.sample(uv_px)
        if not self.is_z_depth:
            values = values * camera.ray_dirs_cam(np.asarray(uv_px, dtype=np.float64).reshape(-1, 2))[:, 2]
        return values

    def inner_box_median_z(self, box: "Box2D", camera: "PinholeCamera", inner_fraction: float) -> Optional[float]:
        """Median z-depth over the map cells that overlap the inner box (None: no valid value there).

        A box smaller than a map cell still overlaps at least one cell, so small, distant elements
        get a value too (the cell they fall in).
        """
        h, w = self.shape
        cu, cv = box.center_px
        half_w, half_h = 0.5 * inner_fraction * box.width_px, 0.5 * inner_fraction * box.height_px
        sx, sy = self._scale()
        c0 = min(max(int(np.floor((cu - half_w) * sx)), 0), w - 1)
        c1 = min(max(int(np.ceil((cu + half_w) * sx)) - 1, c0), w - 1)
        r0 = min(max(int(np.floor((cv - half_h) * sy)), 0), h - 1)
        r1 = min(max(int(np.ceil((cv + half_h) * sy)) - 1, r0), h - 1)
        patch = self.depth_m[r0 : r1 + 1, c0 : c1 + 1].astype(np.float64)
        if not self.is_z_depth:
            rows, cols = np.mgrid[r0 : r1 + 1, c0 : c1 + 1]
            rays_z = camera.ray_dirs_cam(self.cell_centers_px(cols.reshape(-1), rows.reshape(-1)))[:, 2]
            patch = patch.reshape(-1) * rays_z
        values = patch.reshape(-1)
        values = values[np.isfinite(values) & (values > 0)]
        return float(np.median(values)) if values.size else None

    def float16_rounded(self) -> "DepthMap":
        d = np.clip(self.depth_m, -FLOAT16_MAX_M, FLOAT16_MAX_M).astype(np.float16).astype(np.float32)
        return DepthMap(d, self.is_z_depth, self.is_metric, self.source_width_px, self.source_height_px)


def sample_boxes(
    depth_map: DepthMap,
    camera: "PinholeCamera",
    detections: Sequence["Detection2D"],
    reference_sample: str = "center",
    inner_fraction: float = 0.5,
) -> list[BoxDepth]:
    """Both samples per box; ``depth_m`` is the one named by ``reference_sample`` (z-depth)."""
    if not detections:
        return []
    centers = np.array([d.box.center_px for d in detections], dtype=np.float64)
    center_z = depth_map.sample_z(centers, camera)
    out = []
    for det, cz in zip(detections, center_z):
        box_z = depth_map.inner_box_median_z(det.box, camera, inner_fraction)
        c = float(cz)
        ref = c if reference_sample == "center" or box_z is None else box_z
        out.append(BoxDepth(ref, is_z_depth=True, is_metric=depth_map.is_metric, center_depth_m=c, box_depth_m=box_z))
    return out


class DepthMapCache:
    """Float16 maps on disk, keyed by dataset / model / frame / camera."""

    def __init__(self, cache_dir: str | Path, model_key: str) -> None:
        self.root = Path(cache_dir).expanduser()
        self.model_key = model_key

    def path(self, dataset: str, frame_token: str, camera: str) -> Path:
        return self.root / dataset / self.model_key / f"{frame_token}.{camera}.npz"

    def load(self, dataset: str, frame_token: str, camera: str) -> Optional[DepthMap]:
        p = self.path(dataset, frame_token, camera)
        if not p.is_file():
            return None
        try:
            with np.load(p, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                if meta.get("format") != CACHE_FORMAT:
                    return None
                return DepthMap(
                    data["depth"].astype(np.float32),
                    bool(meta["is_z_depth"]),
                    bool(meta["is_metric"]),
                    int(meta["source_width_px"]),
                    int(meta["source_height_px"]),
                )
        except (OSError, ValueError, KeyError):  # unreadable or partial: recompute and overwrite
            return None

    def save(self, dataset: str, frame_token: str, camera: str, depth_map: DepthMap) -> Path:
        p = self.path(dataset, frame_token, camera)
        p.parent.mkdir(parents=True, exist_ok=True)
        meta = {
            "format": CACHE_FORMAT,
            "is_z_depth": depth_map.is_z_depth,
            "is_metric": depth_map.is_metric,
            "source_width_px": depth_map.source_width_px,
            "source_height_px": depth_map.source_height_px,
            "model_key": self.model_key,
        }
        tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
        try:
            with tmp.open("wb") as fh:
                np.savez_compressed(
                    fh,
                    depth=np.clip(depth_map.depth_m, -FLOAT16_MAX_M, FLOAT16_MAX_M).astype(np.float16),
                    meta=np.array(json.dumps(meta, sort_keys=True)),
                )
            os.replace(tmp, p)
        finally:
            if tmp.exists():
                tmp.unlink()
        return p


def model_key(backend: str, source: str, **settings: object) -> str:
    """A short, stable cache key of a model: backend, source, settings, and the local weights' size/mtime."""
    parts: dict[str, object] = {"backend": backend, "source": source, **settings}
    p = Path(source).expanduser()
    if p.exists():
        files = sorted(p.rglob("*")) if p.is_dir() else [p]
        parts["files"] = [(f.name, f.stat().st_size, int(f.stat().st_mtime)) for f in files if f.is_file()]
    digest = hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]
    return f"{backend}-{digest}"


def load_rgb(view: "CameraView", frame_token: str) -> np.ndarray:
    """The camera image as (H, W, 3) uint8 RGB; FrameError naming the frame and the file otherwise.

    The same OpenCV decode as the frame's shared ``FrameImages`` (so a map is the same whether the
    image came from there or from here).
    """
    return FrameImages(frame_token).rgb(view)


def torch_device(device: str, backend: str):
    """A torch device from the config string (cpu, cuda, cuda:N, auto); ConfigError if unavailable."""
    import torch

    name = (device or "cpu").strip()
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        raise ConfigError(f"depth backend {backend}: unknown device {device!r} (use cpu, cuda, cuda:N or auto)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"depth backend {backend}: device {device!r} asked for, but torch sees no CUDA GPU")
    return dev


class DenseDepthBackend:
    """Base of the network backends: maps per camera (cached), batched per frame, sampled per box.

    Subclasses set ``name``, ``model_key`` and ``max_batch`` and implement ``predict_maps``: one
    network pass over a list of RGB images of the same size. ``images_predicted`` counts the
    images that went through the network (not the ones read from the cache).
    """

    name = "dense"
    provides_reference = True
    reads_images = True  # estimate_views takes the frame's shared FrameImages (one decode per image for every model)
    max_batch = 8
    # the reference's uncertainty, a log-depth sigma, for the robust fusion rule: monocular metric networks
    # reach AbsRel 0.05-0.1 in their training domain and 0.2-0.3 outside it (small, distant elements
    # against the sky are the hard case); measure yours with te-label eval-depth and set it per backend
    reference_sigma_log = 0.25

    def __init__(
        self, *, cache_dir: Optional[str] = None, reference_sample: str = "center", inner_fraction: float = 0.5, **_: object
    ) -> None:
        if reference_sample not in REFERENCE_SAMPLES:
            raise ConfigError(f"depth.reference_sample must be one of {list(REFERENCE_SAMPLES)}, got {reference_sample!r}")
        if not 0.0 < float(inner_fraction) <= 1.0:
            raise ConfigError(f"depth.inner_fraction must be in (0, 1], got {inner_fraction}")
        self.reference_sample = reference_sample
        self.inner_fraction = float(inner_fraction)
        self._cache_dir = cache_dir
        self._cache: Optional[DepthMapCache] = None
        self.images_predicted = 0
        self.network_calls = 0

    # -- subclass API -------------------------------------------------------------------------
    model_key: str = "dense"

    def predict_maps(self, images: list[np.ndarray], views: Sequence["CameraView"]) -> list[DepthMap]:
        raise NotImplementedError

    # -- shared -------------------------------------------------------------------------------
    @property
    def cache(self) -> Optional[DepthMapCache]:
        if self._cache_dir and self._cache is None:
            self._cache = DepthMapCache(self._cache_dir, self.model_key)
        return self._cache

    def needs_image(self, frame: "Frame", view: "CameraView") -> bool:
        """Whether a lift of this camera would run the network (no cached map), i.e. needs the pixels."""
        cache = self.cache
        return cache is None or not cache.path(frame.key.dataset, frame.key.frame_token, view.name).is_file()

    def _run_network(self, frame: "Frame", views: Sequence["CameraView"], shared: Optional[FrameImages] = None) -> list[DepthMap]:
        token = frame.key.frame_token
        shared = shared if shared is not None else FrameImages(token)
        images = [shared.rgb(v) for v in views]
        out: list[Optional[DepthMap]] = [None] * len(views)
        groups: dict[tuple, list[int]] = {}
        for i, img in enumerate(images):
            groups.setdefault(img.shape, []).append(i)
        for idx in groups.values():
            for start in range(0, len(idx), max(1, self.max_batch)):
                chunk = idx[start : start + max(1, self.max_batch)]
                try:
                    maps = self.predict_maps([images[i] for i in chunk], [views[i] for i in chunk])
                except (RuntimeError, ValueError) as exc:  # e.g. out of GPU memory, a bad input size
                    raise FrameError(
                        token,
                        f"depth backend {self.name} failed on {[views[i].name for i in chunk]}: {exc}",
                        views[chunk[0]].image_path,
                        "depth",
                    ) from None
                self.network_calls += 1
                self.images_predicted += len(chunk)
                for i, m in zip(chunk, maps):
                    out[i] = m
        return [m for m in out if m is not None]

    def depth_maps(self, frame: "Frame", views: Sequence["CameraView"], images: Optional[FrameImages] = None) -> list[DepthMap]:
        """One map per view, from the cache where present, else from one batched network pass.

        ``images``: the frame's decoded images (shared with the detector); an image not there yet is
        decoded into it, so nothing is read twice.
        """
        cache, key = self.cache, frame.key
        maps: list[Optional[DepthMap]] = [cache.load(key.dataset, key.frame_token, v.name) if cache else None for v in views]
        missing = [i for i, m in enumerate(maps) if m is None]
        if missing:
            fresh = self._run_network(frame, [views[i] for i in missing], images)
            for i, m in zip(missing, fresh):
                if cache is not None:
                    m = m.float16_rounded()
                    cache.save(key.dataset, key.frame_token, views[i].name, m)
                maps[i] = m
        return [m for m in maps if m is not None]

    def estimate_views(
        self,
        frame: "Frame",
        items: Sequence[tuple["CameraView", Sequence["Detection2D"]]],
        images: Optional[FrameImages] = None,
    ) -> list[list[BoxDepth]]:
        """Reference depths for several cameras of a frame; the cameras go through the network together."""
        items = [(v, d) for v, d in items]
        with_boxes = [i for i, (_, d) in enumerate(items) if d]
        result: list[list[BoxDepth]] = [[] for _ in items]
        if not with_boxes:
            return result
        maps = self.depth_maps(frame, [items[i][0] for i in with_boxes], images)
        for i, m in zip(with_boxes, maps):
            view, dets = items[i]
            result[i] = sample_boxes(m, view.camera, dets, self.reference_sample, self.inner_fraction)
        return result

    def estimate(self, frame: "Frame", view: "CameraView", detections: Sequence["Detection2D"]) -> list[BoxDepth]:
        return self.estimate_views(frame, [(view, detections)])[0]
