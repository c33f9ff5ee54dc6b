"""Helpers for the depth tests (imported by tests/test_depth_*.py): offline environment, tiny models, an oracle.

Importing this module sets the offline environment before transformers or ultralytics are
imported: ``HF_HUB_OFFLINE=1``, ``TRANSFORMERS_OFFLINE=1``, ``YOLO_OFFLINE=1`` and a writable
``YOLO_CONFIG_DIR`` holding matplotlib's DejaVuSans as ``Arial.ttf`` (Ultralytics otherwise
reaches for a font download). The CLI subprocesses of ``conftest.run_cli`` inherit it.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Sequence


def offline_env() -> Path:
    cfg = Path(tempfile.gettempdir()) / f"te-label-test-yolo-config-{os.getuid()}"
    cfg.mkdir(parents=True, exist_ok=True)
    font = cfg / "Arial.ttf"
    if not font.is_file():
        import matplotlib

        shutil.copy(Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf", font)
    os.environ["HF_HUB_OFFLINE"] = "1"
    os.environ["TRANSFORMERS_OFFLINE"] = "1"
    os.environ["YOLO_OFFLINE"] = "1"
    os.environ.setdefault("YOLO_CONFIG_DIR", str(cfg))
    return cfg


offline_env()

import numpy as np  # noqa: E402

from te_label.stages.depth import BoxDepth  # noqa: E402


def build_tiny_depth_anything(folder: Path, seed: int = 0, metric: bool = True, image_px: int = 140) -> Path:
    """A Depth Anything with a 2-layer, 32-wide DINOv2 backbone and random weights, saved with its processor.

    The weights are drawn from a seeded normal around the default init so that the map varies
    across the image (the default init gives a constant map).
    """
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessor

    torch.manual_seed(seed)
    backbone = Dinov2Config(
        image_size=518,
        patch_size=14,
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        out_indices=[1, 2],
        reshape_hidden_states=False,
    )
    config = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=32,
        neck_hidden_sizes=[16, 32],
        reassemble_factors=[2, 1],
        fusion_hidden_size=16,
        head_hidden_size=8,
        depth_estimation_type="metric" if metric else "relative",
        max_depth=80,
    )
    model = DepthAnythingForDepthEstimation(config).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    model.save_pretrained(folder)
    DPTImageProcessor(
        do_resize=True, size={"height": image_px, "width": image_px}, keep_aspect_ratio=True, ensure_multiple_of=14, do_pad=False
    ).save_pretrained(folder)
    return Path(folder)


def build_tiny_yolo_depth(path: Path, seed: int = 0, cal_b: float | None = None, noise: float = 0.03) -> Path:
    """yolo26n-depth from its packaged yaml, random weights (head perturbed so the map varies), saved as .pt."""
    import torch
    from ultralytics import YOLO

    torch.manual_seed(seed)
    yolo = YOLO("yolo26n-depth.yaml", task="depth")
    head = yolo.model.model[-1]
    with torch.no_grad():
        for p in head.parameters():
            p.add_(torch.randn_like(p) * noise)
        if cal_b is not None:
            head.cal_b.fill_(cal_b)
    yolo.save(str(path))
    return Path(path)


class TruthDepth:
    """Test-only oracle backend: the true z-depth of each element's center, from the sample's truth table.

    ``model`` is the truth.parquet path; boxes are matched by (frame_token, te_id). This is the
    "ideal depth reference" of the fusion test: it returns the rendered depth of the element.
    """

    name = "truth-oracle"

    def __init__(self, model: str | None = None, **_: object) -> None:
        import pyarrow.parquet as pq

        rows = pq.read_table(model, columns=["frame_token", "te_id", "depth_m"]).to_pylist()
        self.depth = {(r["frame_token"], str(r["te_id"])): float(r["depth_m"]) for r in rows}

    def estimate(self, frame, view, detections: Sequence) -> list[BoxDepth]:
        return [BoxDepth(self.depth[(frame.key.frame_token, str(d.te_id))]) for d in detections]


def truth_rows(sample: Path) -> dict[tuple[str, str], dict]:
    import pyarrow.parquet as pq

    return {(r["frame_token"], str(r["te_id"])): r for r in pq.read_table(sample / "truth.parquet").to_pylist()}


def element_errors(run_dir: Path, sample: Path) -> dict[tuple[str, str], float]:
    """(frame_token, te_id) -> 3D center error (m) of every lifted element of a run."""
    from te_label.io.shards.reader import read_frames

    truth = truth_rows(sample)
    out = {}
    for rec in read_frames(run_dir):
        for te in rec.tes:
            t = truth[(rec.frame_token, te.te_id)]
            out[(rec.frame_token, te.te_id)] = float(np.linalg.norm(np.array(te.center_ego_m) - np.array(t["center_ego_m"])))
    return out
