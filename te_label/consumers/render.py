"""Pictures of labelled frames: the front image with the boxes, and a BEV panel.

``FrameRenderer(run_dir)`` reads ``RUN/config.json`` for the dataset, its dataroot and version
(the images and LiDAR are read from there, through the dataset adapter), and the BEV grid
(``te_label.consumers.planner.bev``). ``render(token, path)`` writes one PNG:

- left: the first selected camera's image (scaled to ``image_width_px``), each TE's box outlined in
  its class colour, labelled ``class depth`` with ``L`` (LiDAR) or ``M`` (monocular);
- right: the BEV grid in picture orientation (forward up, left on the left; ``scale_px`` pixels per
  cell): the heatmap (each cell tinted with the colour of its strongest channel, by its value),
  the cell grid, the LiDAR points in the ego frame at the camera time (grey) and the TE centers
  (class-coloured dots, black outline);
- a header line with the frame token, scene, status and TE count.

A frame whose image or sweep cannot be read is still drawn (a grey placeholder / no points).
``layout`` of the result says where everything went, so tests and tools can find it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from PIL import Image, ImageDraw, ImageFont

from te_label.consumers.planner.bev import BevGrid, bev_grid
from te_label.foundation.errors import ConfigError, DatasetError, FrameError, OutputError
from te_label.foundation.records import TE_CLASSES, FrameKey
from te_label.io.shards.reader import shard_files
from te_label.pipeline.run_folder import RunFolder

CLASS_COLORS: tuple[tuple[int, int, int], ...] = (
    (255, 255, 255),  # unknown light
    (235, 40, 40),  # red
    (40, 205, 70),  # green
    (245, 205, 30),  # yellow
    (30, 144, 255),  # go_straight
    (0, 215, 215),  # turn_left
    (160, 60, 230),  # turn_right
    (255, 105, 180),  # no_left_turn
    (255, 140, 0),  # no_right_turn
    (165, 95, 40),  # u_turn
    (150, 150, 0),  # no_u_turn
    (0, 140, 120),  # slight_left
    (120, 110, 255),  # slight_right
)
BACKGROUND = (24, 24, 28)
BEV_BACKGROUND = (12, 14, 20)
GRID_COLOR = (48, 52, 62)
POINT_COLOR = (120, 128, 140)
HEADER_PX = 26
GAP_PX = 8


def _font(size: int) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType sizes
        return ImageFont.load_default()


@dataclass(frozen=True)
class RenderLayout:
    """Where the panels lie in the PNG (pixels)."""

    width_px: int
    height_px: int
    image_origin_px: tuple[int, int]  # top-left of the camera image
    image_scale: float  # PNG pixels per image pixel
    image_size_px: tuple[int, int]  # scaled camera image (w, h)
    bev_origin_px: tuple[int, int]  # top-left of the BEV panel
    scale_px: int  # PNG pixels per BEV cell
    grid_shape: tuple[int, int, int]

    def image_px(self, u_px: float, v_px: float) -> tuple[float, float]:
        """PNG position of camera pixel (u, v)."""
        return (self.image_origin_px[0] + u_px * self.image_scale, self.image_origin_px[1] + v_px * self.image_scale)

    def bev_px(self, grid: BevGrid, x_m: float, y_m: float) -> tuple[float, float]:
        """PNG position of ego point (x, y): forward up, left on the left."""
        _, h, w = self.grid_shape
        col = (grid.lateral_range_m[1] - y_m) / grid.resolution_m  # +y (left) is drawn to the left
        row = (grid.longitudinal_range_m[1] - x_m) / grid.resolution_m  # +x (forward) is drawn up
        return (self.bev_origin_px[0] + col * self.scale_px, self.bev_origin_px[1] + row * self.scale_px)

    def bev_cell_box(self, i: int, j: int) -> tuple[int, int, int, int]:
        """PNG box (x0, y0, x1, y1) of grid cell (i, j) (row i along +x, column j along +y)."""
        _, h, w = self.grid_shape
        r, c = h - 1 - i, w - 1 - j
        x0, y0 = self.bev_origin_px[0] + c * self.scale_px, self.bev_origin_px[1] + r * self.scale_px
        return (x0, y0, x0 + self.scale_px, y0 + self.scale_px)


@dataclass(frozen=True)
class RenderResult:
    path: Path
    frame_token: str
    layout: RenderLayout
    num_tes: int
    notes: tuple[str, ...]  # what could not be drawn (missing image, sweep)
    # PNG box (x0, y0, x1, y1) of each TE's label on the camera image, in the row's TE order (None:
    # another camera's TE); labels are drawn over all boxes, so they may hide parts of other boxes
    label_boxes_px: tuple[Optional[tuple[float, float, float, float]], ...] = ()


def read_run_config(run_dir: Path) -> dict[str, Any]:
    """The run's configuration; OutputError when the folder has none (render needs the dataroot it names)."""
    folder = RunFolder(run_dir)
    if not folder.has_config():
        raise OutputError(
            f"{run_dir} has no config.json (the run's configuration, which names the dataroot); "
            "render and report need a run folder written by te-label run"
        )
    return folder.config_values()


def frame_rows(run_dir: Path, tokens: Optional[Sequence[str]] = None) -> list[dict[str, Any]]:
    """Frame rows of the run's shards (all, or those of ``tokens``, in shard order)."""
    files = shard_files(run_dir)
    if not files:
        raise OutputError(f"no shards in {run_dir}")
    want = None if tokens is None else set(tokens)
    rows = []
    for f in files:
        t = pq.read_table(f)
        if want is not None:
            t = t.filter(pc.is_in(t.column("frame_token"), value_set=pa.array(sorted(want), pa.string())))
        rows.extend(t.to_pylist())
    if want is not None:
        missing = sorted(want - {r["frame_token"] for r in rows})
        if missing:
            raise OutputError(f"{run_dir}: no frame {missing[:5]} in the shards")
    return rows


def pick_frames(rows: Sequence[dict[str, Any]], n: int) -> list[dict[str, Any]]:
    """``n`` frames spread evenly over the run, frames with TEs first."""
    with_te = [r for r in rows if r["num_tes"]]
    rest = [r for r in rows if not r["num_tes"]]
    out: list[dict[str, Any]] = []
    for group in (with_te, rest):
        k = min(n - len(out), len(group))
        if k > 0:
            idx = np.unique(np.linspace(0, len(group) - 1, k).round().astype(int))
            out.extend(group[i] for i in idx)
    return out


class FrameRenderer:
    def __init__(
        self,
        run_dir: str | Path,
        image_width_px: int = 960,
        grid: Optional[BevGrid] = None,
        rows: Optional[Sequence[dict[str, Any]]] = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.cfg = read_run_config(self.run_dir)
        self.grid = grid or bev_grid(self.run_dir)
        self.image_width_px = int(image_width_px)
        if self.image_width_px < 64:
            raise ConfigError(f"image width must be >= 64 px, got {image_width_px}")
        self._rows = {r["frame_token"]: r for r in rows} if rows is not None else None
        self._adapter = None
        self._adapter_scenes: set[str] = set()

    def _row(self, token: str) -> dict[str, Any]:
        if self._rows is not None and token in self._rows:
            return self._rows[token]
        return frame_rows(self.run_dir, [token])[0]

    def _open_adapter(self, rows: Sequence[dict[str, Any]]):
        folder = RunFolder(self.run_dir)
        dataroot = self.cfg.get("dataroot")
        if not dataroot or not Path(dataroot).is_dir():
            raise DatasetError(
                f"{folder.config_path} names dataroot {dataroot!r}, which does not exist here; "
                "render needs the dataset the run labelled"
            )
        scenes = tuple(sorted({r["scene"] for r in rows}))
        if self.cfg.get("dataset") == "navsim":  # NAVSIM selects by log; its scenes are the logs' scenes
            return folder.open_dataset(scenes=scenes, logs=tuple(sorted({r["log"] for r in rows})))
        return folder.open_dataset(scenes=scenes)

    def prepare(self, rows: Sequence[dict[str, Any]]) -> None:
        """Open the dataset once for these frames (else each render opens it for its own scene)."""
        self._adapter = self._open_adapter(rows)
        self._adapter_scenes = {r["scene"] for r in rows}
        if self._rows is None:
            self._rows = {}
        self._rows.update({r["frame_token"]: r for r in rows})

    def render(self, token: str, path: str | Path) -> RenderResult:
        row = self._row(token)
        if self._adapter is None or row["scene"] not in self._adapter_scenes:
            self.prepare([row])
        key = FrameKey(row["dataset"], row["log"], row["scene"], row["scene_token"], row["frame_token"], row["timestamp_us"])
        notes: list[str] = []
        frame = None
        try:
            frame = self._adapter.load_frame(key)
        except FrameError as exc:
            notes.append(str(exc))
        camera = row["cameras"][0]["camera"] if row["cameras"] else (self.cfg.get("cameras") or ["?"])[0]
        image = self._camera_image(frame, camera, notes)
        points_ego = self._points_ego(frame, camera, notes)
        tes = list(row["tes"])

        scale = self.image_width_px / image.width
        img = image.resize((self.image_width_px, max(1, round(image.height * scale))), Image.BILINEAR)
        _, gh, gw = self.grid.shape
        scale_px = max(2, img.height // gh)
        bev_w, bev_h = gw * scale_px, gh * scale_px
        width = img.width + GAP_PX + bev_w
        height = HEADER_PX + max(img.height, bev_h)
        layout = RenderLayout(
            width,
            height,
            (0, HEADER_PX),
            scale,
            (img.width, img.height),
            (img.width + GAP_PX, HEADER_PX),
            scale_px,
            self.grid.shape,
        )
        canvas = Image.new("RGB", (width, height), BACKGROUND)
        canvas.paste(img, layout.image_origin_px)
        draw = ImageDraw.Draw(canvas)
        font = _font(max(10, int(14 * min(1.0, scale * 1.6))))
        draw.text(
            (6, 5),
            f"{token}  {row['scene']}  {row['status']}  {row['num_tes']} TE(s)"
            + (f"  [{'; '.join(notes)[:140]}]" if notes else ""),
            fill=(230, 230, 230),
            font=_font(14),
        )
        drawn = self._draw_boxes(draw, layout, [t for t in tes if t["camera"] == camera], font)
        labels = iter(drawn)
        label_boxes = tuple(next(labels) if t["camera"] == camera else None for t in tes)
        self._draw_bev(canvas, draw, layout, tes, points_ego)
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.tmp")
        canvas.save(tmp, format="PNG")
        tmp.replace(out)
        return RenderResult(out, token, layout, len(tes), tuple(notes), label_boxes)

    # -- pieces --------------------------------------------------------------------------

    @staticmethod
    def _camera_image(frame: Any, camera: str, notes: list[str]) -> Image.Image:
        size = (1600, 900)
        if frame is not None:
            try:
                view = frame.camera(camera)
                size = (view.camera.width_px, view.camera.height_px)
                with Image.open(view.image_path) as im:
                    return im.convert("RGB")
            except KeyError as exc:
                notes.append(str(exc.args[0]))
            except (OSError, ValueError, SyntaxError) as exc:
                notes.append(f"{camera} image cannot be read: {exc}")
        return Image.new("RGB", size, (60, 60, 60))

    @staticmethod
    def _points_ego(frame: Any, camera: str, notes: list[str]) -> np.ndarray:
        """The sweep in the ego frame at the camera's time (the frame of ``center_ego_m``)."""
        if frame is None or frame.lidar is None:
            return np.zeros((0, 3))
        try:
            points = frame.lidar.load()[:, :3]
            view = frame.camera(camera)
        except FrameError as exc:
            notes.append(str(exc))
            return np.zeros((0, 3))
        except KeyError:
            return np.zeros((0, 3))
        ego_cam_SE3_lidar = view.world_SE3_ego.inverse().compose(frame.lidar.world_SE3_ego).compose(frame.lidar.ego_SE3_lidar)
        return ego_cam_SE3_lidar.transform_points(points)

    @staticmethod
    def _draw_boxes(
        draw: ImageDraw.ImageDraw, layout: RenderLayout, tes: Sequence[dict], font: Any
    ) -> list[tuple[float, float, float, float]]:
        """Outline each TE's box, then label each; returns the label boxes (PNG pixels), in ``tes`` order."""
        labels = []
        width = max(1, round(2 * min(1.0, layout.image_scale * 1.6)))
        for te in tes:
            b = te["box"]
            color = CLASS_COLORS[te["class_id"]] if 0 <= te["class_id"] < len(CLASS_COLORS) else (255, 0, 255)
            x0, y0 = layout.image_px(b["x_min_px"], b["y_min_px"])
            x1, y1 = layout.image_px(b["x_max_px"], b["y_max_px"])
            draw.rectangle([x0, y0, max(x1, x0 + 1), max(y1, y0 + 1)], outline=color, width=width)
        for te in tes:
            b = te["box"]
            color = CLASS_COLORS[te["class_id"]] if 0 <= te["class_id"] < len(CLASS_COLORS) else (255, 0, 255)
            x0, y0 = layout.image_px(b["x_min_px"], b["y_min_px"])
            src = "L" if te["depth_source"] == "lidar" else "M"
            label = f"{te['class_name']} {te['depth_m']:.1f}m {src}"
            tb = draw.textbbox((0, 0), label, font=font)
            th = tb[3] - tb[1]
            ty = max(layout.image_origin_px[1], y0 - th - 4)
            label_box = (x0, ty, x0 + (tb[2] - tb[0]) + 4, ty + th + 3)
            draw.rectangle(list(label_box), fill=(0, 0, 0))
            draw.text((x0 + 2, ty - tb[1] + 1), label, fill=color, font=font)
            labels.append(label_box)
        return labels

    def _draw_bev(
        self, canvas: Image.Image, draw: ImageDraw.ImageDraw, layout: RenderLayout, tes: Sequence[dict], points_ego: np.ndarray
    ) -> None:
        grid, s = self.grid, layout.scale_px
        c, h, w = grid.shape
        centers = np.array([t["center_ego_m"] for t in tes], dtype=np.float64).reshape(-1, 3)
        classes = np.array([t["class_id"] for t in tes], dtype=np.int64)
        heat = grid.heatmap(centers, classes, [t.get("kind") for t in tes])
        # channel colours: the colour of the first class drawn into each channel
        ch_color = np.zeros((c, 3))
        for cid, ch in enumerate(grid.channels.class_to_channel):
            if ch >= 0 and not ch_color[ch].any():
                ch_color[ch] = CLASS_COLORS[cid]
        value = heat.max(axis=0)  # (h, w), rows along +x, columns along +y
        strongest = heat.argmax(axis=0)
        rgb = np.empty((h, w, 3))
        rgb[:] = BEV_BACKGROUND
        rgb = rgb * (1 - value[..., None]) + ch_color[strongest] * value[..., None]
        rgb = rgb[::-1, ::-1]  # picture orientation: forward up, left on the left
        panel = np.repeat(np.repeat(rgb.round().astype(np.uint8), s, axis=0), s, axis=1)
        step = 1 if s >= 6 else max(1, round(5.0 / grid.resolution_m))  # lines at every cell, or every 5 m
        panel[:: s * step, :] = GRID_COLOR
        panel[:, :: s * step] = GRID_COLOR
        panel[-1, :] = GRID_COLOR
        panel[:, -1] = GRID_COLOR
        ox, oy = layout.bev_origin_px
        if len(points_ego):
            _, inside = grid.cells_of(points_ego)
            p = points_ego[inside]
            col = ((grid.lateral_range_m[1] - p[:, 1]) / grid.resolution_m * s).astype(np.int64)
            row = ((grid.longitudinal_range_m[1] - p[:, 0]) / grid.resolution_m * s).astype(np.int64)
            ok = (col >= 0) & (col < w * s) & (row >= 0) & (row < h * s)
            panel[row[ok], col[ok]] = POINT_COLOR
        canvas.paste(Image.fromarray(panel, "RGB"), layout.bev_origin_px)
        ex, ey = layout.bev_px(grid, 0.0, 0.0)  # the ego origin, when on the panel
        if ox <= ex <= ox + w * s and oy <= ey <= oy + h * s:
            draw.polygon([(ex, ey - 8), (ex - 5, ey + 4), (ex + 5, ey + 4)], outline=(255, 255, 255))
        rad = max(3, s // 2)
        _, inside = grid.cells_of(centers)
        for k in np.flatnonzero(inside):
            px, py = layout.bev_px(grid, centers[k, 0], centers[k, 1])
            color = CLASS_COLORS[classes[k]] if 0 <= classes[k] < len(CLASS_COLORS) else (255, 0, 255)
            draw.ellipse([px - rad, py - rad, px + rad, py + rad], fill=color, outline=(0, 0, 0))


def legend_items() -> list[tuple[str, tuple[int, int, int]]]:
    return [(c.name, CLASS_COLORS[c.class_id]) for c in TE_CLASSES]
