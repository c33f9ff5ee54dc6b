"""``te-label run`` and ``te-label lift``: label a dataset (resumable)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, List, Optional

import typer

from te_label.cli import PANEL_LABEL, app, guard, split_values, write_json


def _label_command(command_stages: tuple[str, ...]) -> Callable:
    def command(
        out: Path = typer.Option(None, "--out", "-o", help="Output run folder (shards/, run.json)."),
        pipeline: Optional[Path] = typer.Option(None, "--pipeline", "-p", help="Pipeline YAML (e.g. pipelines/nuscenes.yaml)."),
        dataroot: Optional[Path] = typer.Option(None, "--dataroot", help="Dataset root (the nuScenes dataroot)."),
        dataset: Optional[str] = typer.Option(None, "--dataset", help="Dataset adapter name (default nuscenes)."),
        version: Optional[str] = typer.Option(
            None, "--dataset-version", help="nuScenes version folder (default: the only v1.0-* present)."
        ),
        openlanev2: Optional[Path] = typer.Option(
            None, "--openlanev2", help="OpenLane-V2 folder: 2D TE boxes joined to the frames."
        ),
        boxes: Optional[Path] = typer.Option(
            None, "--boxes", help="Boxes file (.jsonl/.json/.parquet) to lift instead of OpenLane-V2."
        ),
        camera: Optional[List[str]] = typer.Option(
            None, "--camera", help="Camera(s) to label; repeat or comma-separate (default CAM_FRONT)."
        ),
        scene: Optional[List[str]] = typer.Option(None, "--scene", help="Only these scenes (names); repeat or comma-separate."),
        log: Optional[List[str]] = typer.Option(
            None, "--log", help="NAVSIM: only these logs (pickle names); repeat or comma-separate."
        ),
        tokens: Optional[Path] = typer.Option(
            None, "--tokens", help="NAVSIM: only the frames of this token-list file (one token per line)."
        ),
        subset: Optional[str] = typer.Option(
            None, "--subset", help="OpenLane-V2: only subset A or B (the official segment-id ranges)."
        ),
        limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N frames."),
        depth_backend: Optional[str] = typer.Option(
            None,
            "--depth-backend",
            help="Monocular reference depth: size-prior, depth-anything, ultralytics-depth, unidepth, none (LiDAR only).",
        ),
        depth_model: Optional[str] = typer.Option(
            None, "--depth-model", help="Depth network: a local folder / weights file, or a hub id you name."
        ),
        depth_device: Optional[str] = typer.Option(None, "--depth-device", help="Depth network device: cpu, cuda, cuda:N, auto."),
        depth_cache: Optional[Path] = typer.Option(
            None, "--depth-cache", help="Cache dense depth maps here (float16) so re-lifting skips the network."
        ),
        fusion: Optional[str] = typer.Option(
            None, "--fusion", help="Fusion rule: robust (default), reference, lidar-cluster, lidar-median, mono."
        ),
        box_center_sigma_rel: Optional[float] = typer.Option(
            None,
            "--box-center-sigma-rel",
            help="Boxes from a detector: their centres' 1-sigma error as a share of the long side, which widens the "
            "robust rule's 90% bounds (eval-detect --size-bins measures it; 0.03 for te-label-sample). Default 0: annotated boxes.",
        ),
        frames_per_shard: Optional[int] = typer.Option(
            None, "--frames-per-shard", help="Frames per Parquet shard (default 500)."
        ),
        stages: Optional[str] = typer.Option(None, "--stages", help="Stages to chain, comma-separated (e.g. detect,lift,topo)."),
        workers: Optional[int] = typer.Option(None, "--workers", "-j", help="Worker processes for the CPU stages (Ray: actors)."),
        device: Optional[str] = typer.Option(
            None, "--device", help="Model stages: cpu, cuda:0, or cuda:0,cuda:1 (one worker per GPU)."
        ),
        executor: Optional[str] = typer.Option(None, "--executor", help="local (default) or ray."),
        ray_address: Optional[str] = typer.Option(
            None, "--ray-address", help="Ray cluster address (default: start Ray locally)."
        ),
        shard: Optional[str] = typer.Option(
            None, "--shard", help="Run only units i, i+N, ... of the work list: i/N (job arrays)."
        ),
        retries: Optional[int] = typer.Option(
            None, "--retries", help="Retries of a failed unit before it is reported (default 2)."
        ),
        detect_model: Optional[str] = typer.Option(
            None,
            "--model",
            help="detect stage: Ultralytics weights (.pt), model yaml, or te-label-sample (built in, the default).",
        ),
        encoder: Optional[str] = typer.Option(
            None, "--encoder", help="topo stage: sentence encoder (all-MiniLM-L6-v2, a local BERT folder, or none)."
        ),
        aggregate: bool = typer.Option(
            True, "--aggregate/--no-aggregate", help="After labelling, place each static element once per scene (multi-frame)."
        ),
        require_lidar: bool = typer.Option(
            False,
            "--require-lidar",
            help="A frame whose LiDAR file is missing is an error (default: lift it from the image alone, flagged lidar_status missing).",
        ),
        strict_images: bool = typer.Option(
            False,
            "--strict-images",
            help="Decode every image in the image check (default: JPEG marker / PNG CRC structure check, ~13x cheaper).",
        ),
        strict: bool = typer.Option(False, "--strict", help="Fail (exit 5) at the first frame error."),
        force: bool = typer.Option(False, "--force", help="Redo everything: remove this folder's shards first."),
        prune: bool = typer.Option(
            False, "--prune", help="Remove this configuration's shards outside this run's selection (else refused)."
        ),
        retry_errors: bool = typer.Option(
            False, "--retry-errors", help="Relabel only the frames whose rows are errors (e.g. after repairing files)."
        ),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
        summary_json: Optional[Path] = typer.Option(None, "--summary-json", help="Also write the run summary here."),
    ) -> None:
        def go() -> int:
            from te_label.pipeline import load_config
            from te_label.pipeline.summary import format_summary
            from te_label.runs.job import run_job

            overrides = {
                "out": str(out) if out else None,
                "dataroot": str(dataroot) if dataroot else None,
                "dataset": dataset,
                "version": version,
                "openlanev2": str(openlanev2) if openlanev2 else None,
                "boxes": str(boxes) if boxes else None,
                "box_source": "boxes" if boxes else ("openlanev2" if openlanev2 else None),
                "cameras": split_values(camera),
                "scenes": split_values(scene),
                "logs": split_values(log),
                "tokens": str(tokens) if tokens is not None else None,  # a token-list file
                "subset": subset,
                "limit": limit,
                "depth": {
                    "backend": depth_backend,
                    "model": depth_model,
                    "device": depth_device,
                    "cache_dir": str(depth_cache) if depth_cache else None,
                },
                "fusion": {"method": fusion, "box_center_sigma_rel": box_center_sigma_rel},
                "topo": {"encoder": encoder},
                "detect": {"model": detect_model},
                "frames_per_shard": frames_per_shard,
                # `te-label lift`: just that stage (validated with the rest, like any option)
                "stages": command_stages if command_stages != ("run",) else (split_values([stages]) if stages else None),
                "workers": workers,
                "device": device,
                "executor": executor,
                "ray_address": ray_address,
                "shard": shard,
                "retries": retries,
                "aggregate": None if aggregate else False,
                "require_lidar": require_lidar or None,
                "strict_images": strict_images or None,
                "strict": strict or None,
                "force": force or None,
                "prune": prune or None,
                "retry_errors": retry_errors or None,
                "progress": None if progress else False,
            }
            cfg = load_config(pipeline, overrides)
            summary = run_job(cfg)
            typer.echo(format_summary(summary.totals))
            typer.echo(
                f"labelled {summary.frames_labelled} frame(s) this run, {summary.shards_written} shard(s) written, "
                f"{summary.shards_skipped} already present; {summary.out / 'shards'}"
            )
            if summary_json:
                write_json(summary_json, summary.as_dict())
            return 0

        guard(go)

    return command


app.command("run", help="Chain the stages over a dataset (resumable: rerun to continue).", rich_help_panel=PANEL_LABEL)(
    _label_command(("run",))
)
app.command("lift", help="Lift 2D boxes (OpenLane-V2 or a boxes file) to 3D with LiDAR and depth.", rich_help_panel=PANEL_LABEL)(
    _label_command(("lift",))
)
