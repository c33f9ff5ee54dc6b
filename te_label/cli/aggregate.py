"""``te-label aggregate``: multi-frame aggregation of a labelled run folder (RUN/aggregate/)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from te_label.cli import PANEL_LABEL, app, echo_err, guard


@app.command("aggregate", rich_help_panel=PANEL_LABEL)
def aggregate_cmd(
    run_dir: Path = typer.Argument(..., help="A labelled run folder (shards/ and config.json)."),
    force: bool = typer.Option(False, "--force", help="Recompute the aggregate tables that exist."),
    truth: Optional[Path] = typer.Option(
        None, "--truth", help="Also compare single-frame and aggregated errors against this truth table."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the summary (and the comparison) as JSON."),
) -> None:
    """Track each static traffic element over its scene, place it once, smooth light states; writes RUN/aggregate/<shard>.parquet."""

    def go() -> int:
        from te_label.pipeline.folder_guard import RunLock
        from te_label.pipeline.run_folder import RunFolder
        from te_label.runs.aggregate import aggregate_run

        folder = RunFolder(run_dir).path
        lock = RunLock(folder)
        if folder.is_dir():  # not while a run labels the folder (a missing folder is aggregate_run's error)
            lock.acquire(False, "", lambda: None)
            lock.prepared()
        try:
            summary = aggregate_run(run_dir, force=force, log=echo_err)
        finally:
            lock.release()
        report = None
        if truth is not None:
            from te_label.consumers.evaluation.aggregate import evaluate_aggregate

            report = evaluate_aggregate(run_dir, truth)
        if as_json:
            typer.echo(json.dumps({**summary, **({"evaluation": report} if report is not None else {})}, indent=2))
            return 0
        typer.echo(
            f"aggregate: {summary['files_written']} file(s) written, {summary['files_skipped']} already present"
            + (f", {len(summary['files_deferred'])} deferred (frames shards missing)" if summary["files_deferred"] else "")
            + f"; {summary['folder']}"
        )
        if summary["files_written"]:
            typer.echo(
                f"scenes: {summary['scenes']}  frames: {summary['frames']}  observations: {summary['observations']}  "
                f"tracks: {summary['tracks']}"
            )
            typer.echo("methods (observations): " + ", ".join(f"{k}={v}" for k, v in summary["methods"].items()))
            if summary["frame_fallback"]:
                typer.echo(
                    "single-frame fallback (frames): " + ", ".join(f"{k}={v}" for k, v in summary["frame_fallback"].items())
                )
            typer.echo(f"light states changed by smoothing: {summary['lights_changed_by_smoothing']}")
        if report is not None:
            from te_label.consumers.evaluation.aggregate import format_report

            typer.echo(format_report(report))
        return 0

    guard(go)
