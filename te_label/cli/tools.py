"""Utility commands: sample, inspect, eval-3d, schema, version."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

from te_label import __version__
from te_label.cli import PANEL_EVALUATE, PANEL_INSPECT, PANEL_TOOLS, app, echo_err, guard, write_json


@app.command("sample", rich_help_panel=PANEL_TOOLS)
def sample_cmd(
    out_dir: Path = typer.Argument(..., help="Folder to write nuscenes/, openlanev2/ and truth.parquet into."),
    frames: int = typer.Option(20, "--frames", "-n", help="Number of keyframes."),
    seed: int = typer.Option(0, "--seed", help="Random seed (the sample is deterministic for a seed)."),
    frames_per_scene: int = typer.Option(10, "--frames-per-scene", help="Keyframes per scene."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a sample already in OUT_DIR."),
    realism: str = typer.Option(
        "realistic",
        "--realism",
        help="realistic (real head/sign sizes, backplates, poles, walls close behind, occluders, box jitter) "
        "or easy (every element at the size prior's size, nothing close behind: exact geometry on perfect data).",
    ),
    style: str = typer.Option(
        "default",
        "--style",
        help="Look of the images: default (fixed), random (domain randomisation, for training data) or holdout "
        "(a look random never draws, for measuring generalisation).",
    ),
) -> None:
    """Generate the built-in sample: a nuScenes-layout dataset with OpenLane-V2 boxes and exact truth."""

    def go() -> int:
        from te_label.foundation.errors import ConfigError
        from te_label.sample import generate_sample

        if frames < 1 or frames_per_scene < 1:
            raise ConfigError("--frames and --frames-per-scene must be >= 1")
        if style not in ("default", "random", "holdout"):
            raise ConfigError(f"--style must be default, random or holdout, got {style!r}")
        s = generate_sample(
            out_dir,
            frames=frames,
            seed=seed,
            frames_per_scene=frames_per_scene,
            overwrite=overwrite,
            realism=realism,
            style=style,
        )
        typer.echo(f"wrote {s.frames} frame(s) in {s.scenes} scene(s), {s.tes} TE(s) to {out_dir}")
        return 0

    guard(go)


@app.command("inspect", rich_help_panel=PANEL_INSPECT)
def inspect_cmd(
    run_dir: Path = typer.Argument(..., help="A run folder (or its shards/ folder)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of the table."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Also write the JSON here."),
) -> None:
    """Frames and scenes, the share with >=1 TE, TEs per class, depth-source mix, errors, topology."""
    inspect_command(run_dir, as_json, json_out)


def inspect_command(run_dir: Path, as_json: bool, json_out: Optional[Path]) -> None:
    """``inspect`` and ``stats``: one summary (``te_label.consumers.stats``)."""

    def go() -> int:
        from te_label.consumers.stats import format_inspect, inspect_json, inspect_run
        from te_label.foundation.errors import OutputError

        try:
            s, t = inspect_run(run_dir)
        except FileNotFoundError as exc:
            raise OutputError(str(exc)) from None
        d = inspect_json(s, t)
        typer.echo(json.dumps(d, indent=2) if as_json else format_inspect(s, t))
        if json_out:
            write_json(json_out, d)
        return 0

    guard(go)


@app.command("eval-3d", rich_help_panel=PANEL_EVALUATE)
def eval3d_cmd(
    run_dirs: List[Path] = typer.Argument(
        ..., help="Run folder(s) with shards; several are compared (labelled by fusion method)."
    ),
    truth: Path = typer.Option(..., "--truth", help="Truth table (e.g. the sample's truth.parquet)."),
    fusion: Optional[List[str]] = typer.Option(
        None,
        "--fusion",
        help="Compare fusion methods (comma-separated, e.g. reference,lidar-cluster,lidar-median,mono): the run is re-lifted "
        "with each under RUN/fusion/<method>/ (resumable; with a depth cache the network does not run again).",
    ),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the report as JSON here."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write a PNG plot of the error against range here."),
) -> None:
    """3D center error of lifted elements against ground truth (median / p90, by source, kind, range; per fusion method)."""

    def go() -> int:
        from te_label.consumers.evaluation.lift3d import (
            compare,
            comparison_json,
            evaluate,
            format_comparison,
            format_report,
            labelled_runs,
            plot_error_vs_range,
        )
        from te_label.foundation.errors import ConfigError
        from te_label.runs.fusion import fusion_variants

        methods = [m.strip() for v in (fusion or []) for m in v.split(",") if m.strip()]
        if methods and len(run_dirs) != 1:
            raise ConfigError("--fusion re-lifts one run with each method: give exactly one run folder")
        if len(run_dirs) == 1 and not methods and not plot:
            report = evaluate(run_dirs[0], truth)
            typer.echo(format_report(report))
            aggregated = _aggregated_errors(run_dirs[0], truth)
            if aggregated is not None:
                from te_label.consumers.evaluation.aggregate import format_report as format_aggregated

                report = {**report, "aggregated": aggregated}
                typer.echo("\nmulti-frame aggregation (RUN/aggregate), single-frame vs aggregated error:")
                typer.echo(format_aggregated(aggregated))
            if json_out:
                write_json(json_out, report)
            return 0
        runs = fusion_variants(run_dirs[0], methods, log=echo_err) if methods else labelled_runs(run_dirs)
        result = compare(runs, truth)
        if len(runs) == 1:
            typer.echo(format_report(next(iter(result["runs"].values()))["report"]))
        else:
            typer.echo(format_comparison(result))
        if json_out:
            write_json(json_out, comparison_json(result))
        if plot:
            typer.echo(f"plot: {plot_error_vs_range(result, plot)}")
        return 0

    guard(go)


def _aggregated_errors(run_dir: Path, truth: Path) -> Optional[dict]:
    """Single-frame vs aggregated errors when the run has aggregate tables, else None."""
    from te_label.pipeline.run_folder import AGGREGATE_DIR, RunFolder

    if not RunFolder(run_dir).table_files(AGGREGATE_DIR):
        return None
    from te_label.consumers.evaluation.aggregate import evaluate_aggregate

    return evaluate_aggregate(run_dir, truth)


@app.command("schema", rich_help_panel=PANEL_TOOLS)
def schema_cmd(folder: Path = typer.Argument(Path("schemas"), help="Folder to write the schema JSON into.")) -> None:
    """Write the shard schema derived from the records (checked in under schemas/)."""

    def go() -> int:
        from te_label.runs.schemas import write_schema_files

        for path in write_schema_files(folder):
            typer.echo(str(path))
        return 0

    guard(go)


@app.command("version", rich_help_panel=PANEL_TOOLS)
def version_cmd() -> None:
    """Print the te-label version."""
    typer.echo(__version__)
