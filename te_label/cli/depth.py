"""``te-label eval-depth``: a depth network against projected LiDAR depth on the same pixels."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from te_label.cli import PANEL_EVALUATE, app, echo_err, guard, split_values, write_json


@app.command("eval-depth", rich_help_panel=PANEL_EVALUATE)
def eval_depth_cmd(
    dataroot: Path = typer.Option(..., "--dataroot", help="Dataset root (the nuScenes dataroot)."),
    depth_backend: Optional[str] = typer.Option(
        None, "--depth-backend", help="Dense depth backend: depth-anything, ultralytics-depth, unidepth."
    ),
    depth_model: Optional[str] = typer.Option(
        None, "--depth-model", help="Depth network: a local folder / weights file, or a hub id you name."
    ),
    depth_device: Optional[str] = typer.Option(None, "--depth-device", help="cpu, cuda, cuda:N, auto."),
    depth_cache: Optional[Path] = typer.Option(None, "--depth-cache", help="Dense depth map cache (shared with lift)."),
    pipeline: Optional[Path] = typer.Option(
        None, "--pipeline", "-p", help="Pipeline YAML: its depth section, dataset, cameras and scenes."
    ),
    dataset: Optional[str] = typer.Option(None, "--dataset", help="Dataset adapter name (default nuscenes)."),
    version: Optional[str] = typer.Option(None, "--dataset-version", help="nuScenes version folder."),
    camera: Optional[List[str]] = typer.Option(None, "--camera", help="Camera(s); repeat or comma-separate (default CAM_FRONT)."),
    scene: Optional[List[str]] = typer.Option(None, "--scene", help="Only these scenes (names)."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N frames."),
    split_by: Optional[str] = typer.Option(None, "--split-by", help="Split by a frame attribute: scene, log, night, rain, ..."),
    min_depth: float = typer.Option(1.0, "--min-depth", help="Ignore LiDAR points closer than this (m)."),
    max_depth: float = typer.Option(80.0, "--max-depth", help="Ignore LiDAR points farther than this (m)."),
    align: str = typer.Option("none", "--align", help="none (metric) or median (per-frame median scaling, for relative models)."),
    per_frame: bool = typer.Option(False, "--per-frame", help="Also print one line per frame."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the report (with per-frame rows) as JSON here."),
) -> None:
    """AbsRel, RMSE_log and delta1 of a depth network against LiDAR, per frame and overall (optionally split)."""

    def go() -> int:
        import dataclasses

        from te_label.consumers.evaluation.depth import evaluate_depth, format_depth_report
        from te_label.foundation.errors import ConfigError
        from te_label.pipeline.config import DepthConfig, read_pipeline_yaml

        values = read_pipeline_yaml(pipeline) if pipeline else {}
        depth_values = dict(values.get("depth") or {})
        for k, v in {
            "backend": depth_backend,
            "model": depth_model,
            "device": depth_device,
            "cache_dir": str(depth_cache) if depth_cache else None,
        }.items():
            if v is not None:
                depth_values[k] = v
        try:
            depth_cfg = DepthConfig(**depth_values)
        except TypeError as exc:
            raise ConfigError(f"depth options: {exc}") from None
        if depth_cfg.backend in ("size-prior", "none"):
            raise ConfigError(
                "eval-depth needs a dense depth network: --depth-backend depth-anything, ultralytics-depth or unidepth"
            )
        cams = split_values(camera) or tuple(values.get("cameras") or ("CAM_FRONT",))
        options = {k: v for k, v in dataclasses.asdict(depth_cfg).items() if k != "backend"}
        report = evaluate_depth(
            dataroot,
            depth_cfg.backend,
            options,
            dataset=dataset or values.get("dataset") or "nuscenes",
            version=version or values.get("version"),
            cameras=cams,
            scenes=split_values(scene) or values.get("scenes"),
            limit=limit,
            split_by=split_by,
            min_depth_m=min_depth,
            max_depth_m=max_depth,
            align=align,
            progress=lambda i, n: echo_err(f"eval-depth: frame {i} of {n}") if n and i % 100 == 0 and i < n else None,
        )
        typer.echo(format_depth_report(report, per_frame=per_frame))
        if json_out:
            write_json(json_out, report)
        return 0

    guard(go)
