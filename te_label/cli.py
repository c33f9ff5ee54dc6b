"""The te-label command line: parses options, builds a config, calls the runner.

Domain errors map to exit codes (see ``te_label.errors``): 2 config, 3 dataset, 4 frame,
5 strict-mode failure, 6 output folder conflict, 130 interrupted.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Callable, List, Optional

import typer

from te_label import __version__
from te_label.errors import TELabelError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Offline 3D traffic-element labels for driving datasets.")


def _err(msg: str) -> None:
    typer.echo(msg, err=True)


def _guard(fn: Callable[[], int | None]) -> None:
    try:
        code = fn() or 0
    except TELabelError as exc:
        _err(f"error: {exc}")
        raise typer.Exit(exc.exit_code)
    except KeyboardInterrupt:
        _err("interrupted: written shards are kept; rerun the same command to resume")
        raise typer.Exit(130)
    raise typer.Exit(code)


def _split(values: Optional[List[str]]) -> Optional[tuple[str, ...]]:
    if not values:
        return None
    out = []
    for v in values:
        out.extend(x.strip() for x in v.split(",") if x.strip())
    return tuple(out)


def _label_command(stages: tuple[str, ...]) -> Callable:
    def command(
        out: Path = typer.Option(None, "--out", "-o", help="Output run folder (shards/, run.json)."),
        pipeline: Optional[Path] = typer.Option(None, "--pipeline", "-p", help="Pipeline YAML (e.g. pipelines/nuscenes.yaml)."),
        dataroot: Optional[Path] = typer.Option(None, "--dataroot", help="Dataset root (the nuScenes dataroot)."),
        dataset: Optional[str] = typer.Option(None, "--dataset", help="Dataset adapter name (default nuscenes)."),
        version: Optional[str] = typer.Option(None, "--dataset-version", help="nuScenes version folder (default: the only v1.0-* present)."),
        openlanev2: Optional[Path] = typer.Option(None, "--openlanev2", help="OpenLane-V2 folder: 2D TE boxes joined to the frames."),
        boxes: Optional[Path] = typer.Option(None, "--boxes", help="Boxes file (.jsonl/.json/.parquet) to lift instead of OpenLane-V2."),
        camera: Optional[List[str]] = typer.Option(None, "--camera", help="Camera(s) to label; repeat or comma-separate (default CAM_FRONT)."),
        scene: Optional[List[str]] = typer.Option(None, "--scene", help="Only these scenes (names); repeat or comma-separate."),
        limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N frames."),
        depth_backend: Optional[str] = typer.Option(None, "--depth-backend", help="Monocular reference depth backend (size-prior)."),
        frames_per_shard: Optional[int] = typer.Option(None, "--frames-per-shard", help="Frames per Parquet shard (default 500)."),
        strict: bool = typer.Option(False, "--strict", help="Fail (exit 5) at the first frame error."),
        force: bool = typer.Option(False, "--force", help="Redo everything: remove this folder's shards first."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
        summary_json: Optional[Path] = typer.Option(None, "--summary-json", help="Also write the run summary here."),
    ) -> None:
        def go() -> int:
            from te_label.pipeline import load_config, run
            from te_label.pipeline.summary import format_summary

            overrides = {
                "out": str(out) if out else None,
                "dataroot": str(dataroot) if dataroot else None,
                "dataset": dataset,
                "version": version,
                "openlanev2": str(openlanev2) if openlanev2 else None,
                "boxes": str(boxes) if boxes else None,
                "box_source": "boxes" if boxes else ("openlanev2" if openlanev2 else None),
                "cameras": _split(camera),
                "scenes": _split(scene),
                "limit": limit,
                "depth": {"backend": depth_backend},
                "frames_per_shard": frames_per_shard,
                "strict": strict or None,
                "force": force or None,
                "progress": None if progress else False,
            }
            cfg = load_config(pipeline, overrides)
            if stages != ("run",):
                cfg = dataclasses.replace(cfg, stages=stages)
            summary = run(cfg)
            typer.echo(format_summary(summary.totals))
            typer.echo(
                f"labelled {summary.frames_labelled} frame(s) this run, {summary.shards_written} shard(s) written, "
                f"{summary.shards_skipped} already present; {summary.out / 'shards'}"
            )
            if summary_json:
                summary_json.write_text(json.dumps(summary.as_dict(), indent=2) + "\n")
            return 0

        _guard(go)

    return command


app.command("run", help="Chain the stages over a dataset (resumable: rerun to continue).")(_label_command(("run",)))
app.command("lift", help="Lift 2D boxes (OpenLane-V2 or a boxes file) to 3D with LiDAR and depth.")(_label_command(("lift",)))


@app.command("sample")
def sample_cmd(
    out_dir: Path = typer.Argument(..., help="Folder to write nuscenes/, openlanev2/ and truth.parquet into."),
    frames: int = typer.Option(20, "--frames", "-n", help="Number of keyframes."),
    seed: int = typer.Option(0, "--seed", help="Random seed (the sample is deterministic for a seed)."),
    frames_per_scene: int = typer.Option(10, "--frames-per-scene", help="Keyframes per scene."),
) -> None:
    """Generate the built-in sample: a nuScenes-layout dataset with OpenLane-V2 boxes and exact truth."""

    def go() -> int:
        from te_label.errors import ConfigError
        from te_label.sample import generate_sample

        if frames < 1 or frames_per_scene < 1:
            raise ConfigError("--frames and --frames-per-scene must be >= 1")
        s = generate_sample(out_dir, frames=frames, seed=seed, frames_per_scene=frames_per_scene)
        typer.echo(f"wrote {s.frames} frame(s) in {s.scenes} scene(s), {s.tes} TE(s) to {out_dir}")
        return 0

    _guard(go)


@app.command("inspect")
def inspect_cmd(
    run_dir: Path = typer.Argument(..., help="A run folder (or its shards/ folder, or shard files)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
) -> None:
    """Summarise written shards: frames, TEs per class, depth sources, errors."""

    def go() -> int:
        from te_label.errors import OutputError
        from te_label.pipeline.summary import format_summary, summarize_shards
        from te_label.shards.reader import shard_files

        files = shard_files(run_dir)
        if not files:
            raise OutputError(f"no shards in {run_dir}")
        s = summarize_shards(files)
        typer.echo(json.dumps(s.as_dict(), indent=2) if as_json else f"{len(files)} shard(s)\n" + format_summary(s))
        return 0

    _guard(go)


@app.command("eval-3d")
def eval3d_cmd(
    run_dir: Path = typer.Argument(..., help="A run folder with shards."),
    truth: Path = typer.Option(..., "--truth", help="Truth table (e.g. the sample's truth.parquet)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the report as JSON here."),
) -> None:
    """3D center error of lifted elements against ground truth (median / p90, by source, kind, range)."""

    def go() -> int:
        from te_label.evaluation.lift3d import evaluate, format_report

        report = evaluate(run_dir, truth)
        typer.echo(format_report(report))
        if json_out:
            json_out.write_text(json.dumps(report, indent=2) + "\n")
        return 0

    _guard(go)


@app.command("schema")
def schema_cmd(folder: Path = typer.Argument(Path("schemas"), help="Folder to write the schema JSON into.")) -> None:
    """Write the shard schema derived from the records (checked in under schemas/)."""

    def go() -> int:
        from te_label.shards.schema import write_schema_file

        typer.echo(str(write_schema_file(folder)))
        return 0

    _guard(go)


@app.command("version")
def version_cmd() -> None:
    """Print the te-label version."""
    typer.echo(__version__)


def main() -> None:
    app()


if __name__ == "__main__":
    sys.exit(main())
