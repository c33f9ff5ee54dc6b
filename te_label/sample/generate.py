"""``generate_sample``: a small synthetic nuScenes + OpenLane-V2 dataset with exact TE truth.

Output (``out_dir``):

- ``nuscenes/``: a nuScenes v1.0 dataroot (tables in ``v1.0-mini/``, CAM_FRONT JPEGs and
  LIDAR_TOP ``.pcd.bin`` sweeps in ``samples/``), keyframes at 2 Hz;
- ``openlanev2/train/<segment>/{info,image/CAM_FRONT}/<cam_ts>.{json,jpg}``: subset_B-style TE
  annotations for most frames (about 10 % have none, never a whole scene), with lane centerlines,
  LCLC and LCTE (``lanes``: a segmented ego lane, and turn connectors where a cross street fits);
- ``truth.parquet``: one row per annotated TE per frame (``writer.TRUTH_SCHEMA``).

Determinism: everything is drawn from ``numpy.random.default_rng([seed, ...])`` streams keyed by
purpose, scene and frame, and tokens are MD5 digests of the seed and the record's role, so a seed
gives byte-identical tables, truth and LiDAR files (and JPEGs encoded from identical pixels).

Timing per keyframe: LiDAR timestamp ``t_lidar_us`` (= ``sample.timestamp``), camera timestamp
``t_cam_us = t_lidar_us - 20..45 ms``; the ego pose differs between the two (two ``ego_pose``
rows per sample). The image is rendered from the ego pose at camera time, the sweep from the
ego pose at LiDAR time.
"""

from __future__ import annotations

import hashlib
import io
import shutil
from dataclasses import dataclass, replace
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from te_label.foundation.errors import ConfigError, OutputError
from te_label.foundation.records.classes import LIGHT, SIGN, TE_CLASSES
from te_label.sample import style as st
from te_label.sample.annotate import TETruth, annotate_frame
from te_label.sample.lanes import build_lanes, find_intersection, frame_annotation
from te_label.sample.lidar import simulate_sweep
from te_label.sample.raycast import RayCaster
from te_label.sample.realism import DEFAULT_REALISM, REALISMS
from te_label.sample.render import render_frame
from te_label.sample.sensors import (
    CAM_FRONT_K,
    CAM_NAME,
    EGO_SE3_CAM_FRONT,
    EGO_SE3_LIDAR_TOP,
    LIDAR_NAME,
    cam_front,
)
from te_label.sample.world import SceneWorld, build_scene
from te_label.sample.writer import (
    NUSCENES_VERSION,
    FrameOut,
    SceneOut,
    SensorCalib,
    truth_table,
    write_nuscenes_tables,
    write_openlanev2_frame,
    write_truth,
)

BASE_TIMESTAMP_US = 1532402927000000
KEYFRAME_INTERVAL_US = 500_000
SCENE_SPACING_US = 60_000_000
LIGHT_CLASSES = tuple(c.class_id for c in TE_CLASSES if c.kind == LIGHT)
SIGN_CLASSES = tuple(c.class_id for c in TE_CLASSES if c.kind == SIGN)
_OUTPUTS = ("nuscenes", "openlanev2", "truth.parquet")

# rng stream keys (new streams are appended, so the existing ones keep their draws)
_RNG_LAYOUT, _RNG_SCENE, _RNG_RENDER, _RNG_LIDAR, _RNG_BOXES, _RNG_SELECT, _RNG_LANES, _RNG_STYLE, _RNG_SIZES = range(9)


class SampleOptionError(ConfigError, ValueError):
    """An argument of ``generate_sample`` is invalid."""


class SampleExistsError(OutputError, FileExistsError):
    """The output folder already holds a sample and ``overwrite`` was not given."""


@dataclass(frozen=True)
class SampleSummary:
    out_dir: Path
    nuscenes_root: Path  # dataroot; tables in nuscenes_root / nuscenes_version
    nuscenes_version: str
    openlanev2_root: Path  # holds train/<segment_id>/...
    truth_path: Path
    num_frames: int
    num_scenes: int
    num_tes: int  # truth rows (annotated TEs over all frames)
    num_tes_with_lidar: int  # truth rows with num_lidar_hits > 0
    num_frames_without_annotation: int  # frames with no OpenLane-V2 file
    num_frames_without_tes: int  # frames whose annotation has no TE

    # short aliases (as the CLI prints them)
    @property
    def frames(self) -> int:
        return self.num_frames

    @property
    def scenes(self) -> int:
        return self.num_scenes

    @property
    def tes(self) -> int:
        return self.num_tes


def _rng(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng([seed, *keys])


def _token(seed: int, *parts: object) -> str:
    return hashlib.md5("|".join(["te_label.sample", str(seed), *map(str, parts)]).encode()).hexdigest()


def _prepare_out_dir(out_dir: Path, overwrite: bool) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    existing = [out_dir / n for n in _OUTPUTS if (out_dir / n).exists()]
    if existing and not overwrite:
        raise SampleExistsError(
            f"{out_dir} already holds sample outputs {[p.name for p in existing]}; pass overwrite=True to replace them"
        )
    for p in existing:
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()


def _scene_te_classes(n_scenes: int, rng: np.random.Generator) -> list[list[int]]:
    """Per scene: all four light states plus extras, and a share of the nine sign classes so that
    every sign class occurs in the sample (round robin over a permutation), plus extras."""
    perm = [int(c) for c in rng.permutation(SIGN_CLASSES)]
    out = []
    for s in range(n_scenes):
        signs = [c for i, c in enumerate(perm) if i % n_scenes == s]
        lights = [int(c) for c in rng.permutation(LIGHT_CLASSES)]
        extra_lights = [int(c) for c in rng.choice(LIGHT_CLASSES, size=int(rng.integers(1, 4)))]
        extra_signs = [int(c) for c in rng.choice(SIGN_CLASSES, size=int(rng.integers(1, 3)))]
        out.append(lights + signs + extra_lights + extra_signs)
    return out


def generate_sample(
    out_dir: Path,
    frames: int = 20,
    seed: int = 0,
    frames_per_scene: int = 10,
    *,
    overwrite: bool = False,
    realism: str = DEFAULT_REALISM,
    style: str = "default",
) -> SampleSummary:
    """Generate the synthetic sample under ``out_dir`` (see the module docstring).

    ``frames`` keyframes are split into scenes of ``frames_per_scene`` (the last may be shorter).
    When ``frames >= 8`` the last frame of the first scene shows no TE; when ``frames >= 5``
    about 10 % of the frames (at least one, never a scene's first) get no OpenLane-V2 file.
    Raises ``SampleExistsError`` (a FileExistsError) when ``out_dir`` already holds sample outputs
    and ``overwrite`` is False (with ``overwrite`` only those outputs are removed first), and
    ``SampleOptionError`` (a ValueError) for invalid arguments. ``realism``: ``realistic`` (the
    default; ``te_label.sample.realism``: real head and sign sizes, backplates, poles through
    boxes, walls close behind, partial occluders, box jitter, stopped and fast ego) or ``easy``
    (every element at the size prior's size, boxes 0-1.5 px loose: exact geometry on perfect data).

    ``style`` (``te_label.sample.style``): ``default`` (the fixed look), ``random`` (domain
    randomisation for training data) or ``holdout`` (a look ``random`` never draws, for
    evaluating how a detector generalises).
    """
    if realism not in REALISMS:
        raise SampleOptionError(f"realism must be one of {list(REALISMS)}, got {realism!r}")
    if style not in st.STYLES:
        raise SampleOptionError(f"style must be one of {', '.join(st.STYLES)}, got {style!r}")
    if isinstance(frames, bool) or int(frames) != frames or frames < 1:
        raise SampleOptionError(f"frames must be a positive integer, got {frames!r}")
    if isinstance(frames_per_scene, bool) or int(frames_per_scene) != frames_per_scene or frames_per_scene < 1:
        raise SampleOptionError(f"frames_per_scene must be a positive integer, got {frames_per_scene!r}")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise SampleOptionError(f"seed must be a non-negative integer, got {seed!r}")
    frames, frames_per_scene, seed = int(frames), int(frames_per_scene), int(seed)
    out_dir = Path(out_dir)
    _prepare_out_dir(out_dir, overwrite)
    nus_root = out_dir / "nuscenes"
    olv2_root = out_dir / "openlanev2"

    sizes = [frames_per_scene] * (frames // frames_per_scene)
    if frames % frames_per_scene:
        sizes.append(frames % frames_per_scene)
    n_scenes = len(sizes)
    layout_rng = _rng(seed, _RNG_LAYOUT)
    base_us = BASE_TIMESTAMP_US + int(layout_rng.integers(0, 2_000_000))
    classes_per_scene = _scene_te_classes(n_scenes, layout_rng)
    empty_frame = (0, sizes[0] - 1) if frames >= 8 else None

    camera = cam_front()
    sensors = {LIDAR_NAME: _token(seed, "sensor", LIDAR_NAME), CAM_NAME: _token(seed, "sensor", CAM_NAME)}
    scenes_out: list[SceneOut] = []
    frames_out: list[FrameOut] = []
    carry: list[int] = []
    element_base = 0
    for s, n_frames in enumerate(sizes):
        rng_s = _rng(seed, _RNG_SCENE, s)
        start_us = base_us + s * SCENE_SPACING_US + int(rng_s.integers(0, 5_000_000))
        t_lidar = [start_us + i * KEYFRAME_INTERVAL_US + (int(rng_s.integers(-4000, 4001)) if i else 0) for i in range(n_frames)]
        t_cam = [t - int(rng_s.integers(20_000, 45_001)) for t in t_lidar]
        wanted = carry + classes_per_scene[s]
        sizes_range = st.size_range(style)
        scene, unplaced = build_scene(
            s,
            rng_s,
            start_us,
            t_cam,
            wanted,
            empty_frame is not None and empty_frame[0] == s,
            element_base,
            size_rng=None if sizes_range == (1.0, 1.0) else _rng(seed, _RNG_SIZES, s),
            size_range=sizes_range,
            realism=realism,
        )
        scene_style = st.scene_style(style, _rng(seed, _RNG_STYLE, s), [te.class_id for te in scene.tes])
        # lanes and topology: their own stream, laid around the finished layout (which they never change)
        rng_lanes = _rng(seed, _RNG_LANES, s)
        cam_x = np.array([scene.road_SE3_ego(t).compose(EGO_SE3_CAM_FRONT).translation[0] for t in t_cam])
        scene = replace(scene, intersection=find_intersection(scene, cam_x, rng_lanes))
        scene = replace(scene, lanes=build_lanes(scene, cam_x, rng_lanes, scene.intersection))
        element_base += 100 * (1 + len(wanted) // 100)
        carry = list(dict.fromkeys(unplaced))  # classes that found no place try the next scene
        caster = RayCaster(scene.prims)

        start = datetime.fromtimestamp(start_us / 1e6, tz=timezone(timedelta(hours=8)))
        logfile = start.strftime("n015-%Y-%m-%d-%H-%M-%S+0800")
        scene_token = _token(seed, "scene", s)
        calib_cam = SensorCalib(
            _token(seed, "calibrated_sensor", s, CAM_NAME),
            sensors[CAM_NAME],
            CAM_NAME,
            "camera",
            EGO_SE3_CAM_FRONT,
            CAM_FRONT_K.tolist(),
        )
        calib_lidar = SensorCalib(
            _token(seed, "calibrated_sensor", s, LIDAR_NAME), sensors[LIDAR_NAME], LIDAR_NAME, "lidar", EGO_SE3_LIDAR_TOP, []
        )
        sample_tokens = tuple(_token(seed, "sample", s, i) for i in range(n_frames))
        scenes_out.append(
            SceneOut(
                scene_token,
                f"scene-{s + 1:04d}",
                f"{s:05d}",
                _token(seed, "log", s),
                logfile,
                start.strftime("%Y-%m-%d"),
                calib_cam,
                calib_lidar,
                sample_tokens,
            )
        )
        for i in range(n_frames):
            frames_out.append(
                _make_frame(
                    seed,
                    scene,
                    caster,
                    camera,
                    s,
                    i,
                    sample_tokens[i],
                    t_lidar[i],
                    t_cam[i],
                    logfile,
                    nus_root,
                    realism,
                    scene_style,
                )
            )

    first = np.cumsum([0] + sizes[:-1])
    empty_global = None if empty_frame is None else int(first[empty_frame[0]] + empty_frame[1])
    if empty_global is not None and frames_out[empty_global].truths:
        raise RuntimeError(
            f"internal error: frame {empty_global} was laid out to show no TE but shows {len(frames_out[empty_global].truths)}"
        )

    # Frames without an OpenLane-V2 file: never a scene's first frame nor the empty-by-design one;
    # frames with TEs are preferred (the interesting "no annotation" case).
    n_missing = max(1, round(0.1 * frames)) if frames >= 5 else 0
    sel_rng = _rng(seed, _RNG_SELECT)
    cands = [k for k in range(frames) if k not in set(first.tolist()) and k != empty_global]
    cands = [cands[i] for i in sel_rng.permutation(len(cands))]
    cands.sort(key=lambda k: len(frames_out[k].truths) == 0)
    missing = set(cands[:n_missing])
    frames_out = [replace(f, in_openlanev2=False) if k in missing else f for k, f in enumerate(frames_out)]

    for f in frames_out:
        if f.in_openlanev2:
            write_openlanev2_frame(olv2_root, scenes_out[f.scene_index], f, nus_root / f.cam_filename)
    write_nuscenes_tables(nus_root, scenes_out, frames_out, sensors)
    table = truth_table(scenes_out, frames_out)
    truth_path = write_truth(out_dir / "truth.parquet", table)
    return SampleSummary(
        out_dir=out_dir,
        nuscenes_root=nus_root,
        nuscenes_version=NUSCENES_VERSION,
        openlanev2_root=olv2_root,
        truth_path=truth_path,
        num_frames=frames,
        num_scenes=n_scenes,
        num_tes=table.num_rows,
        num_tes_with_lidar=sum(1 for f in frames_out for t in f.truths if t.num_lidar_hits > 0),
        num_frames_without_annotation=len(missing),
        num_frames_without_tes=sum(1 for f in frames_out if f.in_openlanev2 and not f.truths),
    )


def _make_frame(
    seed: int,
    scene: SceneWorld,
    caster: RayCaster,
    camera,
    s: int,
    i: int,
    sample_token: str,
    t_lidar_us: int,
    t_cam_us: int,
    logfile: str,
    nus_root: Path,
    realism: str = DEFAULT_REALISM,
    scene_style: st.SceneStyle = st.DEFAULT_STYLE,
) -> FrameOut:
    world_SE3_ego_lidar = scene.world_SE3_ego(t_lidar_us)
    world_SE3_ego_cam = scene.world_SE3_ego(t_cam_us)
    # LiDAR and truth first (their own rng streams): the style's occluders are drawn over truth boxes.
    sweep = simulate_sweep(scene, caster, world_SE3_ego_lidar.compose(EGO_SE3_LIDAR_TOP), _rng(seed, _RNG_LIDAR, s, i))
    lidar_filename = f"samples/{LIDAR_NAME}/{logfile}__{LIDAR_NAME}__{t_lidar_us}.pcd.bin"
    (nus_root / lidar_filename).parent.mkdir(parents=True, exist_ok=True)
    (nus_root / lidar_filename).write_bytes(sweep.to_bytes())

    truths: list[TETruth] = annotate_frame(
        scene,
        caster,
        camera,
        world_SE3_ego_cam,
        world_SE3_ego_lidar,
        EGO_SE3_LIDAR_TOP,
        sweep,
        _rng(seed, _RNG_BOXES, s, i),
        realism=realism,
    )
    style_rng = _rng(seed, _RNG_STYLE, s, i)
    look = st.camera_look(scene_style.name, style_rng)
    img = render_frame(
        scene,
        camera,
        world_SE3_ego_cam.compose(EGO_SE3_CAM_FRONT),
        _rng(seed, _RNG_RENDER, s, i),
        style=scene_style,
        look=look,
        occlude_boxes=[t.box_px for t in truths],
        style_rng=style_rng,
    )
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=look.jpeg_quality, subsampling=0)
    jpeg = buf.getvalue()
    cam_filename = f"samples/{CAM_NAME}/{logfile}__{CAM_NAME}__{t_cam_us}.jpg"
    (nus_root / cam_filename).parent.mkdir(parents=True, exist_ok=True)
    (nus_root / cam_filename).write_bytes(jpeg)
    return FrameOut(
        scene_index=s,
        sample_token=sample_token,
        lidar_sd_token=_token(seed, "sample_data", s, i, LIDAR_NAME),
        cam_sd_token=_token(seed, "sample_data", s, i, CAM_NAME),
        lidar_pose_token=_token(seed, "ego_pose", s, i, LIDAR_NAME),
        cam_pose_token=_token(seed, "ego_pose", s, i, CAM_NAME),
        t_lidar_us=t_lidar_us,
        t_cam_us=t_cam_us,
        world_SE3_ego_lidar=world_SE3_ego_lidar,
        world_SE3_ego_cam=world_SE3_ego_cam,
        cam_filename=cam_filename,
        lidar_filename=lidar_filename,
        truths=tuple(truths),
        in_openlanev2=True,
        lane_annotation=frame_annotation(scene.lanes, scene.road_SE3_ego(t_cam_us), [t.te_index for t in truths]),
    )
