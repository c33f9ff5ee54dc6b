"""`te-label render` draws what it says where it says; `te-label report` references images that exist."""

import re
from html.parser import HTMLParser

import numpy as np
import pytest
from conftest import run_cli
from consume_common import labelled_sample20
from PIL import Image

from te_label.consumers.planner import bev_grid
from te_label.consumers.render import CLASS_COLORS, FrameRenderer, frame_rows


@pytest.fixture(scope="module")
def run_dir(sample20, tmp_path_factory):
    return labelled_sample20(sample20, tmp_path_factory)


def _busiest(run_dir):
    rows = frame_rows(run_dir)
    grid = bev_grid(run_dir)
    return max(rows, key=lambda r: (sum(grid.cells_of(np.array([t["center_ego_m"]]))[1][0] for t in r["tes"]), r["num_tes"]))


def test_render_one_frame_draws_boxes_and_bev(run_dir, tmp_path):
    row = _busiest(run_dir)
    png = tmp_path / "f.png"
    proc = run_cli("render", run_dir, "--frame", row["frame_token"], "--out", png, check=True)
    assert str(png) in proc.stdout and f"({row['num_tes']} TE(s)" in proc.stdout
    im = np.asarray(Image.open(png).convert("RGB"))
    # the layout: a 960 px wide camera image (1600 x 900 scaled by 0.6) and a 60 x 60 cell BEV panel at 9 px per cell
    again = FrameRenderer(run_dir).render(row["frame_token"], tmp_path / "again.png")
    lay = again.layout
    assert lay.image_size_px == (960, 540) and lay.scale_px == 9 and lay.grid_shape == (13, 60, 60)
    assert im.shape == (lay.height_px, lay.width_px, 3) == (26 + 540, 960 + 8 + 540, 3)
    assert np.array_equal(im, np.asarray(Image.open(tmp_path / "again.png").convert("RGB")))  # deterministic

    # each box's left edge, half way down, has its class colour where no label covers it: labels are
    # drawn over all boxes (black background), and on the realistic sample the far elements' boxes
    # crowd around the vanishing point, under their neighbours' labels
    labels = [lb for lb in again.label_boxes_px if lb is not None]
    assert len(again.label_boxes_px) == len(row["tes"]) and len(labels) == len(row["tes"])  # all CAM_FRONT
    hits = []
    for te in row["tes"]:
        b = te["box"]
        x, y = lay.image_px(b["x_min_px"], (b["y_min_px"] + b["y_max_px"]) / 2)
        px, py = int(round(x)), int(round(y))
        if any(x0 <= px <= x1 and y0 <= py <= y1 for x0, y0, x1, y1 in labels):
            continue
        hits.append(tuple(im[py, px]) == CLASS_COLORS[te["class_id"]])
    assert len(hits) >= 3 and sum(hits) >= 0.8 * len(hits), hits
    x0, y0, x1, y1 = labels[-1]  # the label drawn last lies where it says: its black background
    assert tuple(im[int(y0) + 1, int(x0) + 1]) == (0, 0, 0) and x1 - x0 > 20 and y1 - y0 > 8

    grid = bev_grid(run_dir)
    drawn = 0
    for te in row["tes"]:
        _, inside = grid.cells_of(np.array([te["center_ego_m"]]))
        px, py = lay.bev_px(grid, *te["center_ego_m"][:2])
        if inside[0]:
            drawn += tuple(im[int(py), int(px)]) == CLASS_COLORS[te["class_id"]]  # the TE dot
        else:
            x0, y0 = lay.bev_origin_px
            assert not (x0 <= px < x0 + 540 and y0 <= py < y0 + 540)  # outside the grid: off the panel
    assert drawn >= 1
    bev = im[26 : 26 + 540, 968 : 968 + 540]
    assert (bev == (120, 128, 140)).all(axis=-1).sum() > 500  # LiDAR points
    assert (bev == (48, 52, 62)).all(axis=-1).sum() > 60 * 540  # the cell grid
    # the cell next to a drawn TE is tinted by the heatmap: background * (1 - v) + class colour * v
    centers = np.array([t["center_ego_m"] for t in row["tes"]])
    heat = grid.heatmap(centers, np.array([t["class_id"] for t in row["tes"]]))
    cells, inside = grid.cells_of(centers)
    i, j = cells[int(np.flatnonzero(inside)[0])]
    v, ch = heat[:, i + 1, j].max(), heat[:, i + 1, j].argmax()
    assert 0.4 < v < 1
    expect = tuple(int(round(a)) for a in np.array((12, 14, 20)) * (1 - v) + np.array(CLASS_COLORS[ch]) * v)
    x0, y0, x1, y1 = lay.bev_cell_box(int(i) + 1, int(j))
    colours, counts = np.unique(im[y0 + 1 : y1, x0 + 1 : x1].reshape(-1, 3), axis=0, return_counts=True)
    assert tuple(colours[counts.argmax()]) == expect


def test_render_sample_writes_several(run_dir, tmp_path):
    out = tmp_path / "pics"
    proc = run_cli("render", run_dir, "--sample", "3", "--out", out, "--width", "480", check=True)
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) == 3 and len(proc.stdout.strip().splitlines()) == 3
    for p in pngs:
        w, h = Image.open(p).size
        assert (w, h) == (480 + 8 + 60 * 4, 26 + 270)  # 1600 x 900 at 0.3; 60 x 60 cells at 270 // 60 = 4 px
    missing = run_cli("render", run_dir, "--frame", "no-such-token")
    assert missing.returncode == 6 and "no-such-token" in missing.stderr


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.imgs, self.links = [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a["src"])
        if tag in ("a", "link", "script") and (a.get("href") or a.get("src")):
            self.links.append(a.get("href") or a.get("src"))


def test_report_references_existing_images(run_dir, tmp_path):
    out = tmp_path / "report"
    proc = run_cli("report", run_dir, "--out", out, "--limit", "5", "--width", "320", check=True)
    index = out / "index.html"
    assert str(index) in proc.stdout
    html = index.read_text()
    refs = _Refs()
    refs.feed(html)
    assert len(refs.imgs) == 5 and len(set(refs.imgs)) == 5
    for src in refs.imgs + refs.links:
        assert not re.match(r"^[a-z]+://", src) and not src.startswith("/")  # offline, relative
        path = out / src
        assert path.is_file() and Image.open(path).size[0] == 320 + 8 + 180
    rows = {r["frame_token"]: r for r in frame_rows(run_dir)}
    shown = [src.split("/")[-1][:-4] for src in refs.imgs]
    assert all(t in rows for t in shown) and sum(rows[t]["num_tes"] > 0 for t in shown) == 5  # frames with TEs first
    for t in shown:
        assert f">{rows[t]['num_tes']}<" in html.split(f'id="{t}"')[1].split("</table>")[0]  # its TE count
    assert "frames with &gt;=1 TE" in html and "<script" not in html
