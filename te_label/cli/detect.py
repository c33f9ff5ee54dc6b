"""``te-label detect``, ``te-label train-detector``, ``te-label eval-detect``: the 2D TE detector."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import List, Optional

import typer

from te_label.cli import PANEL_EVALUATE, PANEL_LABEL, PANEL_TRAIN, app, guard, write_json
from te_label.cli import split_values as _split


def _scales(value: Optional[str]) -> Optional[tuple[float, ...]]:
    from te_label.foundation.errors import ConfigError

    if value is None:
        return None
    if value.strip().lower() in ("", "none", "off", "1", "1.0"):
        return ()
    try:
        return tuple(float(x) for x in value.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"--tta-scales expects comma-separated numbers (e.g. 0.7,1.0,1.4), got {value!r}") from None


def detect_config(pipeline: Optional[Path], overrides: dict) -> tuple[dict, "object"]:
    """(dataset selection, DetectConfig) from the pipeline YAML's keys, the command line winning."""
    from te_label.pipeline.config import DetectConfig, build_section, read_pipeline_yaml

    values = read_pipeline_yaml(pipeline) if pipeline else {}
    selection = {k: values.get(k) for k in ("dataset", "version", "cameras", "scenes")}
    detect_values = dict(values.get("detect") or {})
    for k, v in overrides.pop("detect").items():
        if v is not None:
            detect_values[k] = v
    for k, v in overrides.items():
        if v is not None:
            selection[k] = v
    if detect_values.get("tta_scales") == ():
        detect_values["tta_scales"] = None
    cfg = build_section(DetectConfig, detect_values, f"{pipeline or 'config'}.detect")
    selection["dataset"] = selection.get("dataset") or "nuscenes"
    cams = selection.get("cameras") or ("CAM_FRONT",)
    selection["cameras"] = tuple([cams] if isinstance(cams, str) else cams)
    scenes = selection.get("scenes")
    selection["scenes"] = tuple([scenes] if isinstance(scenes, str) else scenes) if scenes else None
    return selection, cfg


@app.command("detect", rich_help_panel=PANEL_LABEL)
def detect_cmd(
    out: Path = typer.Option(
        ..., "--out", "-o", help="Boxes file to write (.jsonl, .json or .parquet), the format `te-label lift --boxes` reads."
    ),
    dataroot: Path = typer.Option(..., "--dataroot", help="Dataset root (the nuScenes dataroot)."),
    model: Optional[str] = typer.Option(
        None,
        "--model",
        "-m",
        help="Ultralytics weights (.pt), a model yaml with TE names, or te-label-sample (built in, the default: it only knows the generated sample).",
    ),
    pipeline: Optional[Path] = typer.Option(
        None, "--pipeline", "-p", help="Pipeline YAML: its dataset keys and `detect:` section."
    ),
    dataset: Optional[str] = typer.Option(None, "--dataset", help="Dataset adapter name (default nuscenes)."),
    version: Optional[str] = typer.Option(
        None, "--dataset-version", help="nuScenes version folder (default: the only v1.0-* present)."
    ),
    camera: Optional[List[str]] = typer.Option(
        None, "--camera", help="Camera(s) to detect in; repeat or comma-separate (default CAM_FRONT)."
    ),
    scene: Optional[List[str]] = typer.Option(None, "--scene", help="Only these scenes (names); repeat or comma-separate."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N frames."),
    imgsz: Optional[int] = typer.Option(
        None, "--imgsz", help="Network input size in px (default: the model card's, else 1280: tiny lights want a large input)."
    ),
    conf: Optional[float] = typer.Option(None, "--conf", help="Confidence threshold (default 0.25)."),
    iou: Optional[float] = typer.Option(None, "--iou", help="NMS IoU threshold (default 0.6)."),
    max_det: Optional[int] = typer.Option(None, "--max-det", help="Detections per image at most (default 100)."),
    device: Optional[str] = typer.Option(None, "--device", help="cpu, cuda, cuda:N or auto (default cpu)."),
    tta_scales: Optional[str] = typer.Option(
        None, "--tta-scales", help="Multi-scale TTA factors, e.g. 0.7,1.0,1.4 (default: one scale)."
    ),
    tta_fusion: Optional[str] = typer.Option(None, "--tta-fusion", help="How TTA boxes are fused: wbf (default) or nms."),
    tta_iou: Optional[float] = typer.Option(None, "--tta-iou", help="IoU at which TTA boxes fuse (default 0.55)."),
    tile: Optional[int] = typer.Option(
        None,
        "--tile",
        help="Tiled inference: also run windows of this side (px, e.g. 640) at native resolution, fused with the whole image.",
    ),
    tile_overlap: Optional[int] = typer.Option(
        None, "--tile-overlap", help="Pixels shared by neighbouring windows (default tile/4)."
    ),
    tile_zoom: Optional[float] = typer.Option(
        None, "--tile-zoom", help="Window input = tile * zoom px (default 1: native resolution; 1.5 upsamples)."
    ),
    threshold: Optional[str] = typer.Option(
        None,
        "--threshold",
        help="'card': keep each class's boxes at or above the model card's per-class threshold (te-label calibrate-detect).",
    ),
    batch: Optional[int] = typer.Option(None, "--batch", help="Images per model call (default 1 on CPU, 16 on CUDA)."),
    decode_workers: Optional[int] = typer.Option(
        None,
        "--decode-workers",
        help="Threads decoding images ahead of the model (default 1 on CPU, where the model already uses every core; 4 on CUDA).",
    ),
    queue_size: Optional[int] = typer.Option(
        None, "--queue-size", help="Frames decoded ahead at most (default max(2*batch, 2*workers))."
    ),
    strict: bool = typer.Option(False, "--strict", help="Fail (exit 5) at the first frame error."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    summary_json: Optional[Path] = typer.Option(
        None, "--summary-json", help="Also write the summary (counts, timings, settings) here."
    ),
) -> None:
    """Detect TEs in a dataset's camera images and write them as a boxes file for `te-label lift`."""

    def go() -> int:
        from tqdm import tqdm

        from te_label.foundation.errors import ConfigError
        from te_label.io.datasets import open_adapter
        from te_label.stages.detect import open_box_source
        from te_label.stages.detect.boxes_file import BoxesWriter, check_output
        from te_label.stages.detect.stream import detect_frames

        selection, cfg = detect_config(
            pipeline,
            {
                "dataset": dataset,
                "version": version,
                "cameras": _split(camera),
                "scenes": _split(scene),
                "detect": {
                    "model": model,
                    "imgsz": imgsz,
                    "conf": conf,
                    "iou": iou,
                    "max_det": max_det,
                    "device": device,
                    "tta_scales": _scales(tta_scales),
                    "tta_fusion": tta_fusion,
                    "tta_iou": tta_iou,
                    "batch": batch,
                    "decode_workers": decode_workers,
                    "tile": tile,
                    "tile_overlap": tile_overlap,
                    "tile_zoom": tile_zoom,
                    "threshold": threshold,
                },
            },
        )
        if limit is not None and limit < 1:
            raise ConfigError(f"--limit must be >= 1, got {limit}")
        check_output(out)  # an unknown format is refused before the model loads
        detector = open_box_source(
            "detector",
            cfg.model,
            cameras=selection["cameras"],
            **{k: v for k, v in dataclasses.asdict(cfg).items() if k != "model"},
        )
        adapter = open_adapter(
            selection["dataset"],
            str(dataroot),
            version=selection.get("version"),
            cameras=selection["cameras"],
            scenes=selection["scenes"],
        )
        writer = BoxesWriter(out)
        keys = adapter.frame_keys()
        if limit is not None:
            keys = keys[:limit]
        bar = tqdm(total=len(keys), unit="frame", disable=not progress, dynamic_ncols=True, file=sys.stderr)
        try:
            with writer:
                summary = detect_frames(
                    adapter, keys, detector, writer.write, queue_size=queue_size, strict=strict, progress=bar.update
                )
        finally:
            bar.close()
        d = summary.as_dict()
        d.update({"out": str(out), "settings": detector.settings()})
        typer.echo(
            f"detected {summary.boxes} TE(s) in {summary.frames} frame(s) ({summary.images} image(s)), "
            f"{summary.frames_with_errors} frame error(s); {d['images_per_s']} image(s)/s; {out}"
        )
        if summary.per_class:
            typer.echo("  " + ", ".join(f"{k} {v}" for k, v in sorted(summary.per_class.items())))
        if summary_json:
            write_json(summary_json, d)
        return 0

    guard(go)


@app.command("train-detector", rich_help_panel=PANEL_TRAIN)
def train_cmd(
    out: Path = typer.Option(..., "--out", "-o", help="Folder for the dataset, the runs, model.pt and train_report.json."),
    openlanev2: Optional[Path] = typer.Option(None, "--openlanev2", help="OpenLane-V2 folder (subset_A or subset_B layout)."),
    sample: Optional[Path] = typer.Option(None, "--sample", help="A te-label sample folder (truth.parquet + nuscenes/)."),
    camera: Optional[str] = typer.Option(None, "--camera", help="Front camera name (default CAM_FRONT / ring_front_center)."),
    model: str = typer.Option(
        "yolo26n.yaml",
        "--model",
        "-m",
        help="Model yaml (random weights: yolo26n.yaml, yolo11s.yaml, yolov8n.yaml) or weights on disk.",
    ),
    epochs: int = typer.Option(100, "--epochs", help="Epochs of the first round."),
    imgsz: int = typer.Option(1280, "--imgsz", help="Training input size in px (with --crop the windows are scaled to it)."),
    batch: int = typer.Option(16, "--batch", help="Batch size."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda:N (Ultralytics device string)."),
    workers: int = typer.Option(4, "--workers", help="Data loader workers (Ultralytics uses none on CPU)."),
    crop: Optional[int] = typer.Option(
        None, "--crop", help="Train on windows of this size around the TEs (scale imgsz/crop; detect at that scale)."
    ),
    background_crops: int = typer.Option(1, "--background-crops", help="With --crop: random background windows per image."),
    copy_paste: int = typer.Option(
        0,
        "--copy-paste",
        help="With --crop: paste up to N training elements, rescaled to 10-40 px, onto each background window.",
    ),
    hard_negatives: Optional[Path] = typer.Option(
        None,
        "--hard-negatives",
        help="With --crop: a boxes file of `te-label detect` on these training images; a window more around each "
        "confident detection that overlaps no annotation (hard-negative mining).",
    ),
    hard_negative_conf: float = typer.Option(0.25, "--hard-negative-conf", help="Score a detection needs to be a hard negative."),
    hard_negatives_per_image: int = typer.Option(4, "--hard-negatives-per-image", help="Most hard negatives per image."),
    val_fraction: float = typer.Option(0.2, "--val-fraction", help="Segments/scenes held out when the source has no val split."),
    mosaic: float = typer.Option(1.0, "--mosaic", help="Mosaic probability (the recipe keeps it on)."),
    mixup: float = typer.Option(0.15, "--mixup", help="Mixup probability (the recipe keeps it on)."),
    cls_gain: float = typer.Option(
        1.0, "--cls-gain", help="Classification loss gain (Ultralytics' default 0.5; the recipe raises it)."
    ),
    repeat_threshold: float = typer.Option(
        0.3, "--repeat-threshold", help="Classes in fewer than this fraction of images are over-sampled."
    ),
    max_repeat: float = typer.Option(4.0, "--max-repeat", help="Largest repeat factor."),
    unknown_factor: float = typer.Option(0.5, "--unknown-factor", help="Repeat factor of `unknown` lights (< 1 down-samples)."),
    no_resample: bool = typer.Option(False, "--no-resample", help="Turn class-balanced resampling off."),
    pseudo_epochs: int = typer.Option(0, "--pseudo-epochs", help="> 0: pseudo-label round, then this many more epochs."),
    pseudo_conf: float = typer.Option(0.8, "--pseudo-conf", help="Confidence a pseudo-label needs."),
    pseudo_iou: float = typer.Option(
        0.3, "--pseudo-iou", help="A prediction overlapping every label less than this is a missed TE."
    ),
    pseudo_max_side: Optional[float] = typer.Option(
        None, "--pseudo-max-side", help="Only pseudo-label boxes this small (px; distant TEs)."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed (crops, resampling, Ultralytics)."),
    preset: Optional[str] = typer.Option(
        None, "--preset", help="cpu-tiny: Ultralytics settings for a few CPU epochs on small data."
    ),
    set_: Optional[List[str]] = typer.Option(
        None, "--set", help="Further Ultralytics train arguments, key=value (e.g. lr0=0.003); repeat."
    ),
) -> None:
    """Train a TE detector with the reference recipe; writes OUT/model.pt and OUT/train_report.json."""

    def go() -> int:
        from te_label.training.dataset import RepeatConfig
        from te_label.training.train import TrainSettings, parse_overrides, train_detector

        s = TrainSettings(
            model=model,
            epochs=epochs,
            imgsz=imgsz,
            batch=batch,
            device=device,
            workers=workers,
            crop=crop,
            background_crops=background_crops,
            copy_paste=copy_paste,
            hard_negatives=str(hard_negatives) if hard_negatives is not None else None,
            hard_negative_conf=hard_negative_conf,
            hard_negatives_per_image=hard_negatives_per_image,
            val_fraction=val_fraction,
            mosaic=mosaic,
            mixup=mixup,
            cls=cls_gain,
            repeat=RepeatConfig(repeat_threshold, max_repeat, unknown_factor, not no_resample),
            pseudo_epochs=pseudo_epochs,
            pseudo_conf=pseudo_conf,
            pseudo_iou=pseudo_iou,
            pseudo_max_side_px=pseudo_max_side,
            seed=seed,
            preset=preset,
            overrides=parse_overrides(set_ or []),
        )
        report = train_detector(out, s, openlanev2=openlanev2, sample=sample, camera=camera)
        last = report["rounds"][-1]["metrics"]
        typer.echo(f"weights: {report['weights']}")
        if last:
            where = "the held-out images" if report["dataset"]["val_images"] else "the training images (no held-out split)"
            typer.echo(f"Ultralytics validation on {where}: " + ", ".join(f"{k.split('/')[-1]} {v:.3f}" for k, v in last.items()))
        return 0

    guard(go)


@app.command("eval-detect", rich_help_panel=PANEL_EVALUATE)
def eval_cmd(
    predictions: Path = typer.Argument(..., help="Boxes file with scores (te-label detect output)."),
    truth: Path = typer.Option(
        ..., "--truth", help="Ground truth: OpenLane-V2 folder, the sample's truth.parquet, or a boxes file."
    ),
    dataroot: Optional[Path] = typer.Option(None, "--dataroot", help="Dataset root (needed with an OpenLane-V2 folder)."),
    dataset: str = typer.Option("nuscenes", "--dataset", help="Dataset adapter name."),
    version: Optional[str] = typer.Option(None, "--dataset-version", help="nuScenes version folder."),
    max_det: int = typer.Option(100, "--max-det", help="Detections per image and class counted (COCO maxDets)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the report as JSON here."),
    predicted_only: bool = typer.Option(
        False,
        "--predicted-only",
        help="Evaluate only the annotated images the predictions cover "
        "(default: an annotated image without a row counts with no detections, as DET_t needs).",
    ),
    size_bins: bool = typer.Option(
        False,
        "--size-bins",
        help="Also report recall per box-size bin (sqrt(w*h) < 16, 16-32, >= 32 px) and the box centres' error "
        "(fusion.box_center_sigma_rel) at --size-conf.",
    ),
    size_conf: float = typer.Option(0.25, "--size-conf", help="Score a detection needs to count for --size-bins."),
) -> None:
    """mAP50, mAP50:95, P/R at best F1 (per class and overall) and OpenLane-V2 DET_t."""

    def go() -> int:
        from te_label.consumers.evaluation.detect import evaluate, format_report, write_report

        report = evaluate(predictions, truth, dataroot, dataset, version, max_det, predicted_only)
        typer.echo(format_report(report))
        if size_bins:
            from te_label.consumers.evaluation.calibrate import center_report, size_report

            report["recall_by_size"] = size_report(predictions, truth, dataroot, size_conf, predicted_only)
            typer.echo(
                f"recall by box size (sqrt(w*h), score >= {size_conf:g}; class-aware / class-agnostic): "
                + ", ".join(
                    f"{k} px: {v['recall']:.3f} / {v['recall_agnostic']:.3f} (n={v['gt']})"
                    for k, v in report["recall_by_size"].items()
                    if v["gt"]
                )
            )
            c = report["box_center_error"] = center_report(predictions, truth, dataroot, size_conf, predicted_only)
            if c["matched"]:
                typer.echo(
                    f"box centre error of matched detections (score >= {size_conf:g}, n={c['matched']}): median "
                    f"{c['median_px']:.2f} px / p90 {c['p90_px']:.2f} px; {100 * c['median_rel']:.1f}% / "
                    f"{100 * c['p90_rel']:.1f}% of the long side; sigma_rel {c['sigma_rel']:.3f} "
                    "(fusion.box_center_sigma_rel for the lift's bounds)"
                )
        if json_out:
            write_report(report, json_out)
        return 0

    guard(go)


@app.command("calibrate-detect", rich_help_panel=PANEL_EVALUATE)
def calibrate_cmd(
    predictions: Path = typer.Argument(..., help="Boxes file with scores on a validation set (te-label detect output)."),
    truth: Path = typer.Option(
        ..., "--truth", help="Its ground truth (the sample's truth.parquet, OpenLane-V2 folder, boxes file)."
    ),
    dataroot: Optional[Path] = typer.Option(None, "--dataroot", help="Dataset root (needed with an OpenLane-V2 folder)."),
    target_precision: float = typer.Option(0.95, "--target-precision", help="Precision each class's threshold aims for."),
    card: Optional[Path] = typer.Option(
        None, "--card", help="Model card (MODEL.json) to write class_thresholds into (detect --threshold card reads them)."
    ),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the report as JSON here."),
) -> None:
    """Per-class score thresholds for a target precision, chosen on validation detections."""

    def go() -> int:
        from te_label.consumers.evaluation.calibrate import calibrate, format_calibration

        if not 0.0 < target_precision <= 1.0:
            from te_label.foundation.errors import ConfigError

            raise ConfigError(f"--target-precision must lie in (0, 1], got {target_precision}")
        report = calibrate(predictions, truth, dataroot, target_precision, card)
        typer.echo(format_calibration(report))
        if card:
            typer.echo(f"wrote class_thresholds into {card}")
        if json_out:
            write_json(json_out, report)
        return 0

    guard(go)
