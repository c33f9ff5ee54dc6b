"""What people and planners consume: ``stats``, ``render``, ``report``, ``corrupt``.

The work is done in ``te_label.consumers.planner`` (importable without the CLI); these commands parse
options and print.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from te_label.cli import PANEL_INSPECT, PANEL_TOOLS, app, guard


@app.command("stats", rich_help_panel=PANEL_INSPECT)
def stats_cmd(
    run_dir: Path = typer.Argument(..., help="A run folder (or its shards/ folder)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of the table."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Also write the JSON here."),
) -> None:
    """The same as inspect: frames and scenes, the share with >=1 TE, TEs per class, depth sources, errors."""
    from te_label.cli.tools import inspect_command

    inspect_command(run_dir, as_json, json_out)


@app.command("render", rich_help_panel=PANEL_INSPECT)
def render_cmd(
    run_dir: Path = typer.Argument(..., help="A run folder (its config.json names the dataroot)."),
    frame: Optional[List[str]] = typer.Option(None, "--frame", help="Frame token(s) to draw; repeat or comma-separate."),
    sample: Optional[int] = typer.Option(None, "--sample", help="Draw N frames spread over the run (frames with TEs first)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="A .png (one frame) or a folder (default RUN/render/)."),
    width: int = typer.Option(960, "--width", help="Width of the camera image in the picture (pixels)."),
) -> None:
    """A PNG per frame: the front image with the boxes (class colour, label, depth) and a BEV panel."""

    def go() -> int:
        from te_label.consumers.render import FrameRenderer, frame_rows, pick_frames
        from te_label.foundation.errors import ConfigError

        tokens = [t.strip() for v in (frame or []) for t in v.split(",") if t.strip()]
        if bool(tokens) == (sample is not None):
            raise ConfigError("give --frame TOKEN (one or more) or --sample N")
        if sample is not None and sample < 1:
            raise ConfigError(f"--sample must be >= 1, got {sample}")
        rows = frame_rows(run_dir, tokens) if tokens else pick_frames(frame_rows(run_dir), sample)
        single_png = out is not None and out.suffix.lower() == ".png"
        if single_png and len(rows) != 1:
            raise ConfigError(f"--out {out} names one PNG but {len(rows)} frames are drawn; give a folder")
        folder = out if (out and not single_png) else (run_dir / "render")
        renderer = FrameRenderer(run_dir, image_width_px=width, rows=rows)
        renderer.prepare(rows)
        for row in rows:
            path = out if single_png else folder / f"{row['frame_token']}.png"
            res = renderer.render(row["frame_token"], path)
            typer.echo(f"{res.path}  ({res.num_tes} TE(s){'; ' + '; '.join(res.notes) if res.notes else ''})")
        return 0

    guard(go)


@app.command("report", rich_help_panel=PANEL_INSPECT)
def report_cmd(
    run_dir: Path = typer.Argument(..., help="A run folder (its config.json names the dataroot)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Report folder (default RUN/report/)."),
    limit: int = typer.Option(60, "--limit", help="Frames shown, spread over the run (0: all)."),
    width: int = typer.Option(640, "--width", help="Thumbnail width of the camera image (pixels)."),
) -> None:
    """A static HTML page of thumbnails with per-frame figures, viewable offline."""

    def go() -> int:
        from te_label.consumers.report import write_report
        from te_label.foundation.errors import ConfigError

        if limit < 0:
            raise ConfigError(f"--limit must be >= 0, got {limit}")
        res = write_report(run_dir, out, limit=limit or None, thumb_width_px=width)
        typer.echo(f"{res.index}  ({res.frames} frame(s), {len(res.images)} image(s))")
        return 0

    guard(go)


@app.command("corrupt", rich_help_panel=PANEL_TOOLS)
def corrupt_cmd(
    run_dir: Path = typer.Argument(..., help="The clean run folder."),
    out_dir: Path = typer.Argument(..., help="Folder for the corrupted shards."),
    depth_noise: float = typer.Option(
        0.0, "--depth-noise", help="Relative depth noise S: depth * (1 + S * N(0, 1)), along the ray."
    ),
    drop: float = typer.Option(0.0, "--drop", help="Fraction P of the elements dropped (exactly round(P * N))."),
    false_positives: float = typer.Option(
        0.0, "--false-positives", help="Injected false positives per element R (round(R * N); te_id 'injected:k')."
    ),
    seed: int = typer.Option(0, "--seed", help="Random seed (the output is deterministic for a seed)."),
    force: bool = typer.Option(False, "--force", help="Replace shards already in OUT_DIR."),
) -> None:
    """The robustness protocol: depth noise, dropped TEs, injected false positives, as new shards."""

    def go() -> int:
        from te_label.runs.corrupt import CorruptionSpec, corrupt_run

        s = corrupt_run(run_dir, out_dir, CorruptionSpec(depth_noise, drop, false_positives, seed), force=force)
        typer.echo(
            f"{s.frames} frame(s), {s.tes_in} element(s) in: {s.dropped} dropped, {s.noised} with depth noise, "
            f"{s.injected} injected; {s.tes_out} out -> {out_dir / 'shards'}"
        )
        return 0

    guard(go)
