"""``te-label topo``: topology (lane graph, ego-centric subgraph, sentence, embedding) over a run folder;
``te-label bench2drive-boxes``: Bench2Drive's native TEs as a boxes file and a truth table."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from te_label.cli import PANEL_LABEL, PANEL_TOOLS, app, guard


@app.command("topo", rich_help_panel=PANEL_LABEL)
def topo_cmd(
    run_dir: Path = typer.Argument(..., help="A labelled run folder (shards/ and config.json)."),
    openlanev2: Optional[Path] = typer.Option(None, "--openlanev2", help="OpenLane-V2 folder (default: the run's)."),
    encoder: Optional[str] = typer.Option(
        None, "--encoder", help="Sentence encoder: all-MiniLM-L6-v2 (default, offline), a local model folder, or none."
    ),
    encoder_device: Optional[str] = typer.Option(None, "--encoder-device", help="cpu (default), cuda, cuda:N."),
    max_depth: Optional[int] = typer.Option(None, "--depth", help="LCLC hops from the ego lane (default 1)."),
    straight_threshold_deg: Optional[float] = typer.Option(
        None, "--straight-threshold-deg", help="|heading change| up to this is 'straight' (default 30)."
    ),
    lcte: Optional[str] = typer.Option(None, "--lcte", help="auto (annotation, else geometric), annotation, geometric."),
    force: bool = typer.Option(False, "--force", help="Rewrite topology files that exist."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Write RUN/topology/<shard>.parquet for every frames shard (the topo stage, after the fact)."""

    def go() -> int:
        from te_label.runs.topology import run_topology
        from te_label.runs.topology_summary import format_topology

        options = {
            "encoder": encoder,
            "encoder_device": encoder_device,
            "max_depth": max_depth,
            "straight_threshold_deg": straight_threshold_deg,
            "lcte": lcte,
        }
        result = run_topology(
            run_dir, str(openlanev2) if openlanev2 else None, {k: v for k, v in options.items() if v is not None}, force
        )
        if as_json:
            typer.echo(json.dumps({k: (v.as_dict() if k == "summary" else v) for k, v in result.items()}, indent=2))
        else:
            typer.echo(format_topology(result["summary"]))
            typer.echo(f"topology: {result['written']} file(s) written, {result['skipped']} already present; {result['folder']}")
        return 0

    guard(go)


@app.command("bench2drive-boxes", rich_help_panel=PANEL_TOOLS)
def bench2drive_boxes_cmd(
    dataroot: Path = typer.Argument(..., help="Bench2Drive root (route folders with anno/*.json.gz)."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for boxes.jsonl and truth.parquet."),
    camera: str = typer.Option("CAM_FRONT", "--camera", help="Camera to project the native TEs into."),
    scene: Optional[str] = typer.Option(
        None, "--scene", help="Only these routes (folder names or paths relative to DATAROOT), comma-separated."
    ),
    min_visible: float = typer.Option(
        0.3, "--min-visible", help="Drop a light whose box the depth image shows less visible than this share (0: no test)."
    ),
    max_facing_deg: float = typer.Option(
        60.0,
        "--max-facing-deg",
        help="Drop a light whose face (HD-map lane direction) is turned further than this from the camera.",
    ),
    maps: Optional[Path] = typer.Option(
        None, "--maps", help="Folder of <Town>_HD_map.npz (default: a maps/ folder above the routes)."
    ),
) -> None:
    """Project Bench2Drive's native 3D lights into a camera: a boxes file to lift and a truth table for eval-3d."""

    def go() -> int:
        from te_label.io.datasets.bench2drive import export_native_boxes

        scenes = tuple(s.strip() for s in scene.split(",") if s.strip()) if scene else None
        res = export_native_boxes(
            dataroot,
            out,
            camera=camera,
            scenes=scenes,
            min_visible_fraction=min_visible,
            max_facing_deg=max_facing_deg,
            maps=maps,
        )
        typer.echo(f"{res['frames']} frame(s), {res['boxes']} box(es) -> {res['boxes_path']}; truth -> {res['truth_path']}")
        typer.echo("dropped: " + ", ".join(f"{n} {why}" for why, n in res["dropped"].items()))
        h = res["heads"]
        if h["one_box"]:
            typer.echo(
                f"heads: {h['one_box']} light(s) with the anno's one box (Bench2Drive's collector records one head per light "
                f"actor; the others need light_boxes), {h['with_light_boxes']} with light_boxes"
            )
        for err in res["errors"]:
            typer.echo(f"error: {err}", err=True)
        if res["errors"]:
            typer.echo(f"{len(res['errors'])} frame(s) failed and were skipped", err=True)
        return 0

    guard(go)
