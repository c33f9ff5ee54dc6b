"""Run configuration: pipeline YAML, overridden by the command line, hashed for the shards.

Every option can be set in the YAML; a command-line value (not None) wins. Unknown keys are
errors, so a typo never silently changes a run. The config hash covers what changes the
output content (dataset selection, box source kind, depth, fusion, sharding), not where files
live or how the run is shown.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

import yaml

from te_label.foundation.errors import ConfigError
from te_label.io.datasets.navsim import read_token_file
from te_label.io.shards.schema import SCHEMA_VERSION
from te_label.pipeline.components import COMPONENTS
from te_label.stages.depth import BACKENDS
from te_label.stages.lift.fuse import FUSION_METHODS, NEEDS_REFERENCE

# Whether a field enters the config hash is declared on the field: ``unhashed(...)`` for what does
# not change what is written (where files live, how fast or where a model runs, how the run is
# shown); ``hashed_as_set(...)`` for an option whose presence, not its value, matters.
_HASH = "te_label.hash"  # field metadata: "no" (left out), "set" (hashed as bool(value)), "non_default" (left out at its default)


def unhashed(default: Any = dataclasses.MISSING, **kwargs: Any) -> Any:
    """A config field left out of the config hash."""
    return field(default=default, metadata={_HASH: "no"}, **kwargs)


def hashed_as_set(default: Any = None) -> Any:
    """A config field hashed only as whether it is set (e.g. a cache folder: cached or not)."""
    return field(default=default, metadata={_HASH: "set"})


def hashed_unless_default(default: Any = None) -> Any:
    """A config field hashed only when it differs from its default (an option added after runs existed:
    runs that do not use it keep their hash)."""
    return field(default=default, metadata={_HASH: "non_default"})


def _hashed(obj: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        rule = f.metadata.get(_HASH)
        value = getattr(obj, f.name)
        if rule == "no" or (rule == "non_default" and value == f.default):
            continue
        if rule == "set":
            out[f.name] = bool(value)
        elif dataclasses.is_dataclass(value):
            out[f.name] = _hashed(value)
        else:
            out[f.name] = _plain(value)
    return out


def _plain(value: Any) -> Any:
    return json.loads(json.dumps(value, default=list)) if isinstance(value, (tuple, list, dict)) else value


@dataclass(frozen=True)
class DepthConfig:
    backend: str = "size-prior"  # size-prior | depth-anything | ultralytics-depth | unidepth | none (LiDAR only)
    light_long_side_m: float = 0.90
    sign_long_side_m: float = 0.75
    model: Optional[str] = None  # network backends: a local folder / weights file, or a hub id the user names
    device: str = unhashed("cpu")  # cpu | cuda | cuda:N | auto (where a model runs does not change what it labels)
    cache_dir: Optional[str] = hashed_as_set(None)  # dense maps cached here (float16) so re-lifting skips the network
    reference_sample: str = "center"  # dense maps: the reference is the box-center sample, or "box-median" (inner box)
    inner_fraction: float = 0.5  # dense maps: the inner box is this fraction of the box's width and height
    metric: Optional[bool] = None  # declare a network's output metric (True) / relative (False); None: the backend knows
    imgsz: Optional[int] = None  # ultralytics-depth input size (default 640)
    batch: int = unhashed(8)  # dense networks on a GPU: cameras of a frame per forward pass (CPU: 1)


@dataclass(frozen=True)
class DetectConfig:
    model: Optional[str] = None  # Ultralytics weights (.pt), a model yaml (random weights, for tests), or a built-in
    # name; None: the built-in te-label-sample (it only knows the generated sample; a warning says so)
    imgsz: Optional[int] = None  # None: the model card's detect_imgsz, else 1280 (tiny, distant lights want a large input)
    conf: float = 0.25
    iou: float = 0.6
    max_det: int = 100
    device: str = unhashed("cpu")  # cpu | cuda:N
    tta_scales: Optional[tuple[float, ...]] = None  # multi-scale TTA, e.g. [0.7, 1.0, 1.4]; None: one scale
    tta_fusion: str = "wbf"  # how the scales' boxes are fused: wbf (weighted box fusion) | nms
    tta_iou: float = 0.55  # IoU at which boxes of different scales fuse
    batch: Optional[int] = unhashed(None)  # images per model call; None: 1 on CPU, 16 on CUDA
    decode_workers: Optional[int] = unhashed(None)  # threads decoding ahead of the model; None: 1 on CPU, 4 on CUDA
    tile: Optional[int] = hashed_unless_default(None)  # tiled inference: window side in px (e.g. 640); None: off
    tile_overlap: Optional[int] = hashed_unless_default(None)  # px shared by neighbouring windows; None: tile // 4
    tile_zoom: Optional[float] = hashed_unless_default(None)  # window input = tile * zoom px; None: 1 (native resolution)
    threshold: Optional[str] = hashed_unless_default(None)  # "card": the model card's per-class score thresholds


@dataclass(frozen=True)
class FusionConfig:
    method: str = "robust"
    tolerance_rel: float = 0.2
    tolerance_abs_m: float = 1.0
    band_m: float = 0.5
    min_depth_m: float = 1.0
    cluster_eps_m: float = 0.6  # lidar-cluster: DBSCAN radius
    cluster_min_points: int = 2  # lidar-cluster: DBSCAN core-point neighbours (the point included)
    # robust rule's bound: the box centre's 1-sigma error as a share of the box's long side, on top of the 1 px of
    # an annotation (in quadrature): what a detector's boxes add; eval-detect measures it (box centre sigma_rel)
    box_center_sigma_rel: float = hashed_unless_default(0.0)


@dataclass(frozen=True)
class TopoConfig:
    """The ``topo`` stage (te_label.stages.topo): ego-centric subgraph, sentence, optional embedding."""

    encoder: Optional[str] = "all-MiniLM-L6-v2"  # or a local BERT folder; "none": no embedding
    encoder_device: str = unhashed("cpu")
    encoder_batch: int = unhashed(32)
    max_depth: int = 1  # LCLC hops followed from the ego lane
    straight_threshold_deg: float = 30.0  # heading change up to this is "straight"
    lcte: str = "auto"  # annotation | geometric | auto (annotation where present)


@dataclass(frozen=True)
class BevConfig:
    """The BEV target grid planners train on (read by ``te_label.consumers.planner``; not part of the shards).

    Ego frame: x forward (longitudinal), y left (lateral).
    """

    lateral_range_m: tuple[float, float] = (-15.0, 15.0)
    longitudinal_range_m: tuple[float, float] = (0.0, 30.0)
    resolution_m: float = 0.5
    radius_cells: int = 2
    channels: str = "per-class"  # per-class | grouped (lights by state, signs)


@dataclass(frozen=True)
class RunConfig:
    out: str = unhashed()  # where files live does not change what is written
    dataset: str = "nuscenes"
    dataroot: Optional[str] = unhashed(None)
    version: Optional[str] = None
    cameras: Optional[tuple[str, ...]] = None  # None: the dataset's front camera (CAM_FRONT, CAM_F0, ...)
    scenes: Optional[tuple[str, ...]] = None
    # NAVSIM only: log names (pickle stems) and frame tokens; they AND with scenes (pipeline YAML:
    # a list, or for tokens the path of a token-list file: one token per line)
    logs: Optional[tuple[str, ...]] = None
    tokens: Optional[tuple[str, ...]] = None
    subset: Optional[str] = hashed_unless_default(None)  # OpenLane-V2 only: A or B (the official segment-id ranges)
    limit: Optional[int] = unhashed(None)  # only the first N frames (trials; the shards carry their frames)
    box_source: str = "openlanev2"  # openlanev2 | boxes | detector (the detect stage)
    openlanev2: Optional[str] = unhashed(None)
    boxes: Optional[str] = unhashed(None)
    stages: tuple[str, ...] = ("lift",)
    detect: DetectConfig = field(default_factory=DetectConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    topo: TopoConfig = field(default_factory=TopoConfig)
    bev: BevConfig = unhashed(default_factory=BevConfig)  # read by the planner API, not written into shards
    frames_per_shard: int = 500
    # a frame whose LiDAR file is missing: lifted from the image alone and flagged (lidar_status missing), or
    # with require_lidar an error row as before
    require_lidar: bool = hashed_unless_default(False)
    # the image check of images no model decodes: a structural check (JPEG markers, PNG chunk CRCs), or with
    # strict_images a full decode of every image as well (te_label/io/datasets/images.py)
    strict_images: bool = hashed_unless_default(False)
    # execution (none of it changes what is written)
    workers: int = unhashed(1)  # processes for the CPU stages (local) or actors (ray)
    device: Optional[str] = unhashed(None)  # model stages: cpu, cuda:0, or cuda:0,cuda:1 (one worker per GPU)
    executor: str = unhashed("local")  # local | ray
    ray_address: Optional[str] = unhashed(None)
    shard: Optional[str] = unhashed(None)  # "i/N": only every N-th unit starting at i (Slurm/Kubernetes arrays)
    retries: int = unhashed(2)  # a failed unit is retried this many times, then reported
    aggregate: bool = unhashed(True)  # after labelling, place each static element once per scene (te-label aggregate)
    strict: bool = unhashed(False)
    force: bool = unhashed(False)
    prune: bool = unhashed(False)  # remove this configuration's shards outside this run's selection
    retry_errors: bool = unhashed(False)  # relabel the frames whose rows are errors (the rest is kept)
    progress: bool = unhashed(True)

    def validate(self) -> "RunConfig":
        if not self.out:
            raise ConfigError("an output folder is required (--out)")
        if not self.dataroot:
            raise ConfigError("a dataset root is required (--dataroot)")
        if self.box_source not in ("openlanev2", "boxes", "detector"):
            raise ConfigError(f"box_source must be openlanev2, boxes or detector, got {self.box_source!r}")
        if ("detect" in self.stages) != (self.box_source == "detector"):
            raise ConfigError("the detect stage and box_source: detector go together (boxes come from the detector)")
        if self.box_source == "openlanev2" and not self.openlanev2:
            raise ConfigError("box_source is openlanev2 but no OpenLane-V2 folder was given (--openlanev2), or give --boxes FILE")
        if self.box_source == "boxes" and not self.boxes:
            raise ConfigError("box_source is boxes but no boxes file was given (--boxes)")
        if (self.logs or self.tokens) and self.dataset != "navsim":
            raise ConfigError(
                f"--log and --tokens select NAVSIM logs and frames (pipeline keys logs, tokens); dataset {self.dataset} selects with --scene"
            )
        if self.subset is not None and (
            self.dataset != "openlanev2" or str(self.subset).upper().removeprefix("SUBSET_") not in ("A", "B")
        ):
            raise ConfigError(
                f"subset selects OpenLane-V2 subset A or B (dataset openlanev2); got subset {self.subset!r} "
                f"with dataset {self.dataset}"
            )
        if self.workers < 1:
            raise ConfigError(f"workers must be >= 1, got {self.workers}")
        if self.executor not in ("local", "ray"):
            raise ConfigError(f"executor must be local or ray, got {self.executor!r}")
        if self.retries < 0:
            raise ConfigError(f"retries must be >= 0, got {self.retries}")
        self.shard_slice()
        if self.frames_per_shard < 1:
            raise ConfigError(f"frames_per_shard must be >= 1, got {self.frames_per_shard}")
        if self.limit is not None and self.limit < 1:
            raise ConfigError(f"limit must be >= 1, got {self.limit}")

        if self.fusion.method not in FUSION_METHODS:
            raise ConfigError(f"unknown fusion method {self.fusion.method!r} (known: {sorted(FUSION_METHODS)})")

        if self.depth.backend not in BACKENDS:
            raise ConfigError(f"unknown depth backend {self.depth.backend!r}; known: {sorted(BACKENDS)}")
        if self.depth.backend == "none" and self.fusion.method in NEEDS_REFERENCE:
            raise ConfigError(
                f"depth backend none gives no reference depth, which fusion method {self.fusion.method} needs; "
                "use --fusion lidar-median or lidar-cluster (boxes without LiDAR support are then reported as unlifted)"
            )
        if self.cameras is not None and not self.cameras:
            raise ConfigError("at least one camera is required")

        known = {"detect", "lift", *COMPONENTS}
        unknown_stages = set(self.stages) - known
        if unknown_stages:
            raise ConfigError(f"unknown stages {sorted(unknown_stages)} (known: {sorted(known)})")
        return self

    def shard_slice(self) -> tuple[int, int]:
        """(i, N) of ``--shard i/N``; (0, 1) when unset."""
        if not self.shard:
            return 0, 1
        try:
            i, n = (int(x) for x in str(self.shard).split("/"))
        except ValueError:
            raise ConfigError(f"--shard must look like i/N (e.g. 0/4), got {self.shard!r}") from None
        if n < 1 or not 0 <= i < n:
            raise ConfigError(f"--shard {self.shard}: need 0 <= i < N")
        return i, n

    def hashed_dict(self) -> dict[str, Any]:
        """What the config hash covers: every field not declared ``unhashed``, and the shard schema version."""
        return {**_hashed(self), "schema_version": SCHEMA_VERSION}

    def replace(self, **changes: Any) -> "RunConfig":
        """A copy with ``changes`` (sections as mappings of their own changes), validated again."""
        for name in list(changes):
            if name in _SECTIONS and isinstance(changes[name], Mapping):
                changes[name] = dataclasses.replace(getattr(self, name), **changes[name])
        return dataclasses.replace(self, **changes).validate()

    def config_hash(self) -> str:
        blob = json.dumps(self.hashed_dict(), sort_keys=True, default=list).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self), default=list))


_SECTIONS = {"depth": DepthConfig, "fusion": FusionConfig, "detect": DetectConfig, "bev": BevConfig, "topo": TopoConfig}
_TUPLES = ("cameras", "scenes", "logs", "tokens", "stages", "tta_scales", "lateral_range_m", "longitudinal_range_m")


def build_section(cls: type, values: Mapping[str, Any], where: str) -> Any:
    """A config dataclass (``RunConfig`` or one of its sections) from a mapping; unknown keys are errors
    naming ``where`` (e.g. ``pipelines/detect.yaml.detect``)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown option(s) {unknown}; known: {sorted(names)}")
    kwargs = {}
    for k, v in values.items():
        if k in _SECTIONS and isinstance(v, Mapping):
            v = build_section(_SECTIONS[k], v, f"{where}.{k}")
        elif k in _TUPLES and v is not None:
            v = tuple([v] if isinstance(v, str) else v)
        kwargs[k] = v
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _merge(base: dict, override: Mapping[str, Any]) -> dict:
    out = dict(base)
    for k, v in override.items():
        if v is None:
            continue
        if isinstance(v, Mapping):  # a section: merge its non-None options (an all-None section adds nothing)
            merged = _merge(dict(out[k]) if isinstance(out.get(k), Mapping) else {}, v)
            if merged or k in out:
                out[k] = merged
        else:
            out[k] = v
    return out


def read_pipeline_yaml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"pipeline file does not exist: {p}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"pipeline file {p} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"pipeline file {p} must hold a mapping of options")
    return data


def load_config(
    pipeline: str | Path | None = None, overrides: Mapping[str, Any] | None = None, log: Optional[Callable[[str], None]] = None
) -> RunConfig:
    """Options from the pipeline YAML (if any), then the non-None overrides on top.

    Boxes named on the command line (``--boxes FILE``, ``--openlanev2 DIR``) are the box source even
    when the pipeline file runs the detector: its ``detect`` stage is then dropped, and ``log`` (stderr by
    default) says so in one line. Stages named on the command line are kept as given.
    """
    values: dict[str, Any] = read_pipeline_yaml(pipeline) if pipeline else {}
    overrides = overrides or {}
    values = _merge(values, overrides)
    if "box_source" not in values and values.get("boxes"):
        values["box_source"] = "boxes"
    stages = values.get("stages")
    named = overrides.get("box_source")
    if (
        named in ("boxes", "openlanev2")
        and overrides.get("stages") is None
        and isinstance(stages, (list, tuple))
        and "detect" in stages
    ):
        values["stages"] = [st for st in stages if st != "detect"]
        what = f"--boxes {overrides.get('boxes')}" if named == "boxes" else f"--openlanev2 {overrides.get('openlanev2')}"
        (log or (lambda m: print(m, file=sys.stderr)))(
            f"note: {what} gives the boxes, so the pipeline's detect stage is dropped (stages: {', '.join(values['stages'])})"
        )
    where = str(pipeline) if pipeline else "config"
    if isinstance(values.get("tokens"), (str, Path)):  # a token-list file
        values["tokens"] = read_token_file(values["tokens"])
    if "out" not in values:
        raise ConfigError("an output folder is required (--out)")
    return build_section(RunConfig, values, where).validate()
