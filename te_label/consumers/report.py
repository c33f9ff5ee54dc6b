"""``te-label report``: a static HTML page of rendered frames for review (viewable offline).

Writes ``OUT/index.html`` (default ``RUN/report/``) and one PNG per frame in ``OUT/img/``
(the ``render`` picture at thumbnail width), with per-frame figures: scene, time, status, TE
count, classes, depth sources, median depth and the error when there is one. The page is one
self-contained file (inline CSS, no script, no network); images are referenced by relative path.
"""

from __future__ import annotations

import html
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from te_label.consumers.render import FrameRenderer, frame_rows, legend_items, pick_frames
from te_label.consumers.stats import compute_stats, format_stats

_CSS = """
body{font-family:system-ui,sans-serif;background:#15161a;color:#ddd;margin:16px}
h1{font-size:20px;margin:0 0 8px} pre{background:#1e2026;padding:8px;font-size:12px;overflow:auto}
.grid{display:flex;flex-wrap:wrap;gap:12px} .card{background:#1e2026;padding:8px;width:%dpx;border-radius:4px}
.card img{width:100%%;display:block} .card table{font-size:12px;border-collapse:collapse;width:100%%}
.card td{padding:1px 4px;vertical-align:top} .card td:first-child{color:#999;white-space:nowrap}
.err{color:#ff8080} .legend span{display:inline-block;margin-right:10px;font-size:12px}
.legend b{display:inline-block;width:10px;height:10px;margin-right:3px}
"""


@dataclass(frozen=True)
class ReportResult:
    index: Path
    images: tuple[Path, ...]
    frames: int


def write_report(
    run_dir: str | Path, out_dir: Optional[str | Path] = None, limit: Optional[int] = 60, thumb_width_px: int = 640
) -> ReportResult:
    run = Path(run_dir)
    out = Path(out_dir) if out_dir else run / "report"
    img_dir = out / "img"
    img_dir.mkdir(parents=True, exist_ok=True)
    rows = frame_rows(run)
    chosen = pick_frames(rows, limit) if limit else list(rows)
    order = {r["frame_token"]: i for i, r in enumerate(rows)}
    chosen.sort(key=lambda r: order[r["frame_token"]])
    renderer = FrameRenderer(run, image_width_px=thumb_width_px, rows=chosen)
    if chosen:
        renderer.prepare(chosen)
    stats = compute_stats(run)
    cards, images = [], []
    for r in chosen:
        png = img_dir / f"{r['frame_token']}.png"
        res = renderer.render(r["frame_token"], png)
        images.append(png)
        cards.append(_card(r, os.path.relpath(png, out), res.notes))
    legend = "".join(f'<span><b style="background:rgb{c}"></b>{html.escape(n)}</span>' for n, c in legend_items())
    page = (
        '<!DOCTYPE html>\n<html><head><meta charset="utf-8"><title>te-label report: '
        f"{html.escape(run.name)}</title><style>{_CSS % thumb_width_px}</style></head><body>\n"
        f"<h1>te-label report: {html.escape(str(run))}</h1>\n"
        f"<p>{len(chosen)} of {len(rows)} frame(s) shown (frames with TEs first, spread over the run). "
        "Left: the camera image with the boxes (class colour; depth, L = LiDAR, M = monocular). Right: the BEV grid "
        "(forward up, left on the left), heatmap targets, LiDAR points and TE centers.</p>\n"
        f'<div class="legend">{legend}</div>\n<pre>{html.escape(format_stats(stats))}</pre>\n'
        f'<div class="grid">\n{"".join(cards)}</div>\n</body></html>\n'
    )
    index = out / "index.html"
    tmp = out / ".index.html.tmp"
    tmp.write_text(page)
    tmp.replace(index)
    return ReportResult(index, tuple(images), len(chosen))


def _card(row: dict, src: str, notes: tuple[str, ...]) -> str:
    tes = row["tes"]
    classes = Counter(t["class_name"] for t in tes)
    sources = Counter(t["depth_source"] for t in tes)
    depth = float(np.median([t["depth_m"] for t in tes])) if tes else None
    cells = [
        ("frame", row["frame_token"]),
        ("scene", f"{row['scene']} ({row['log']})"),
        ("time", f"{row['timestamp_us']} us"),
        ("status", row["status"]),
        ("TEs", str(row["num_tes"])),
        ("classes", ", ".join(f"{k} {v}" for k, v in sorted(classes.items())) or "-"),
        (
            "depth",
            ", ".join(f"{k} {v}" for k, v in sorted(sources.items())) + (f"; median {depth:.1f} m" if depth is not None else "")
            or "-",
        ),
    ]
    body = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>" for k, v in cells)
    if row.get("error"):
        body += f'<tr><td>error</td><td class="err">{html.escape(row["error"])}</td></tr>'
    for n in notes:
        body += f'<tr><td>note</td><td class="err">{html.escape(n)}</td></tr>'
    return (
        f'<div class="card" id="{html.escape(row["frame_token"])}"><a href="{html.escape(src)}">'
        f'<img src="{html.escape(src)}" alt="{html.escape(row["frame_token"])}" loading="lazy"></a>'
        f"<table>{body}</table></div>\n"
    )
