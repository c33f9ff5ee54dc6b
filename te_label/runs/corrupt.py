"""``te-label corrupt``: the robustness protocol's corrupted TE sets, written as new shards.

Three corruptions, each at a severity, drawn reproducibly from ``numpy.random.default_rng(seed)``
over the run's real elements (``N`` of them, in shard order):

- ``drop`` P: exactly ``round(P * N)`` elements, chosen uniformly without replacement, are removed.
- ``depth_noise`` S: every element that is kept gets a relative depth error ``s = 1 + S * e``,
  ``e ~ N(0, 1)`` (``s`` clipped to >= 0.05 so it stays in front of the camera). The element moves
  along its viewing ray: ``depth_m`` and ``center_cam_m`` are scaled by ``s``; ``center_ego_m``
  becomes ``c + s * (center_ego_m - c)`` with ``c`` the camera center in the ego frame, and
  ``center_lidar_m`` moves by ``R_lidar_cam (center_cam' - center_cam)``. ``c`` and ``R_lidar_cam``
  are recovered from the shards themselves: a rigid fit of ``center_cam_m`` to ``center_ego_m``
  (and to ``center_lidar_m``) over the elements of each (log, camera) (exact when the extrinsics
  are constant in a log), falling back to all elements of the camera; with fewer than three
  elements the ego origin stands in for ``c`` (counted in the summary). The box, its center and
  the reference/LiDAR depth measurements are unchanged.
- ``false_positives`` R: ``round(R * N)`` injected elements, each a copy of a real element of
  another frame (uniform over elements; its box, class, score and geometry: a plausible TE that is
  not there), placed in a labelled (``ok``) frame drawn uniformly. **Injected elements are
  marked** by ``te_id = "injected:<k>"`` (``INJECTED_PREFIX``), so a reader of the frames table
  alone can tell them apart, and listed in the ``corruption`` component table.

Output: ``OUT/shards/`` (same file names and schema as the input, written with the atomic
writer; ``num_tes`` updated; metadata ``te_label.corruption`` and a new ``config_hash``),
``OUT/corruption/<shard>.parquet`` (one ``CorruptionRow`` per frame: dropped, noised with their
factors, injected with their templates), the other component tables copied unchanged,
``OUT/config.json`` (the source's, plus the corruption) and ``OUT/corruption.json`` (counts).
At severity 0 the shards' rows equal the input's.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import pyarrow.parquet as pq

from te_label.foundation.errors import ConfigError, OutputError
from te_label.foundation.records import STATUS_OK
from te_label.foundation.records.arrow import schema_of
from te_label.io.shards.reader import SHARD_DIR, read_shard_metadata, shard_files
from te_label.io.shards.writer import write_records
from te_label.pipeline.run_folder import RunFolder

INJECTED_PREFIX = "injected:"
CORRUPTION_TABLE = "corruption"
MIN_DEPTH_FACTOR = 0.05
FIT_TOLERANCE_M = 0.25  # a camera-center fit worse than this (max residual) is not used


@dataclass(frozen=True)
class CorruptionSpec:
    depth_noise: float = 0.0  # S: relative depth standard deviation
    drop: float = 0.0  # P: fraction of the real elements removed
    false_positives: float = 0.0  # R: injected elements per real element
    seed: int = 0

    def validated(self) -> "CorruptionSpec":
        for name, v in (("depth-noise", self.depth_noise), ("drop", self.drop), ("false-positives", self.false_positives)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"--{name} must be a finite number >= 0, got {v!r}")
        if self.drop > 1:
            raise ConfigError(f"--drop is a fraction in [0, 1], got {self.drop}")
        return self


@dataclass(frozen=True)
class CorruptionRow:
    """A row of ``OUT/corruption/<shard_id>.parquet``: what was done to one frame."""

    frame_token: str
    dropped_te_ids: tuple[str, ...]
    noised_te_ids: tuple[str, ...]
    depth_factors: tuple[float, ...]  # aligned with noised_te_ids
    injected_te_ids: tuple[str, ...]
    injected_from: tuple[str, ...]  # "<frame_token>/<te_id>" of each injected element's template


class CorruptionTable:
    """The ``corruption`` component table (its schema is checked in as ``schemas/corruption.v1.json``)."""

    name = CORRUPTION_TABLE
    record_type = CorruptionRow
    schema_version = "1"


@dataclass
class CorruptionSummary:
    out: str
    spec: dict
    frames: int
    tes_in: int
    dropped: int
    noised: int
    injected: int
    tes_out: int
    camera_center_fits: dict  # "(log, camera)" | "camera" | "ego-origin" -> elements noised with that center

    def as_dict(self) -> dict:
        return asdict(self)


# -- rigid fits ----------------------------------------------------------------------------------


def fit_rigid(src: np.ndarray, dst: np.ndarray) -> Optional[tuple[np.ndarray, np.ndarray, float]]:
    """(R, t, max residual) with ``dst ~ R src + t`` (least squares), or None when degenerate."""
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    if len(src) < 3:
        return None
    ps, pd = src.mean(0), dst.mean(0)
    a, b = src - ps, dst - pd
    if np.linalg.matrix_rank(a, tol=1e-6) < 2:
        return None
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = pd - r @ ps
    resid = float(np.abs(src @ r.T + t - dst).max())
    return r, t, resid


class _Extrinsics:
    """Camera centers (ego frame) and LiDAR<-camera rotations, fitted from the run's elements."""

    def __init__(self) -> None:
        self.cam: dict[tuple, list] = defaultdict(list)
        self.ego: dict[tuple, list] = defaultdict(list)
        self.lcam: dict[tuple, list] = defaultdict(list)
        self.lidar: dict[tuple, list] = defaultdict(list)
        self._center: dict[tuple, Optional[tuple[np.ndarray, str]]] = {}
        self._rot: dict[tuple, Optional[np.ndarray]] = {}

    def add(self, log: str, te: dict) -> None:
        for key in ((log, te["camera"]), ("*", te["camera"])):
            self.cam[key].append(te["center_cam_m"])
            self.ego[key].append(te["center_ego_m"])
            if te.get("center_lidar_m") is not None:
                self.lcam[key].append(te["center_cam_m"])
                self.lidar[key].append(te["center_lidar_m"])

    def center(self, log: str, camera: str) -> tuple[np.ndarray, str]:
        k = (log, camera)
        if k not in self._center:
            found = None
            for key, label in (((log, camera), "(log, camera)"), (("*", camera), "camera")):
                fit = fit_rigid(self.cam[key], self.ego[key])
                if fit is not None and fit[2] <= FIT_TOLERANCE_M:
                    found = (fit[1], label)
                    break
            self._center[k] = found or (np.zeros(3), "ego-origin")
        return self._center[k]

    def lidar_rotation(self, log: str, camera: str) -> Optional[np.ndarray]:
        k = (log, camera)
        if k not in self._rot:
            rot = None
            for key in ((log, camera), ("*", camera)):
                fit = fit_rigid(self.lcam[key], self.lidar[key])
                if fit is not None:
                    rot = fit[0]
                    break
            self._rot[k] = rot
        return self._rot[k]


def _noised(te: dict, s: float, center: np.ndarray, r_lidar_cam: Optional[np.ndarray]) -> dict:
    out = dict(te)
    cam = np.asarray(te["center_cam_m"], dtype=np.float64)
    cam_new = s * cam
    out["depth_m"] = float(te["depth_m"] * s)
    out["center_cam_m"] = [float(v) for v in cam_new]
    ego = np.asarray(te["center_ego_m"], dtype=np.float64)
    out["center_ego_m"] = [float(v) for v in center + s * (ego - center)]
    if te.get("center_lidar_m") is not None and r_lidar_cam is not None:
        out["center_lidar_m"] = [float(v) for v in np.asarray(te["center_lidar_m"]) + r_lidar_cam @ (cam_new - cam)]
    return out


# -- the command ---------------------------------------------------------------------------------


def corrupt_run(source: str | Path, out: str | Path, spec: CorruptionSpec, force: bool = False) -> CorruptionSummary:
    spec = spec.validated()
    src, dst = Path(source), Path(out)
    files = shard_files(src)
    if not files:
        raise OutputError(f"no shards in {src}")
    if dst.resolve() == src.resolve() or (dst / SHARD_DIR).resolve() in {f.parent.resolve() for f in files}:
        raise OutputError(f"the output folder {dst} must differ from the input {src}")
    if (dst / SHARD_DIR).is_dir() and any((dst / SHARD_DIR).glob("*.parquet")):
        if not force:
            raise OutputError(f"{dst / SHARD_DIR} already holds shards; use another folder or --force")
        for folder in (dst / SHARD_DIR, dst / CORRUPTION_TABLE):
            for p in folder.glob("*.parquet"):
                p.unlink()

    # pass 1: count and index the real elements, fit the extrinsics, find labelled frames
    rng = np.random.default_rng(spec.seed)
    ext = _Extrinsics()
    n_tes = 0
    frame_of_te: list[int] = []
    ok_frames: list[int] = []
    n_frames = 0
    for f in files:
        t = pq.read_table(f, columns=["frame_token", "log", "status", "tes"]).to_pylist()
        for row in t:
            if row["status"] == STATUS_OK:
                ok_frames.append(n_frames)
            for te in row["tes"]:
                if str(te["te_id"]).startswith(INJECTED_PREFIX):
                    raise OutputError(
                        f"{f}: frame {row['frame_token']} already holds an injected element ({te['te_id']}); "
                        "corrupt the clean run"
                    )
                if spec.depth_noise > 0:
                    ext.add(row["log"], te)
                frame_of_te.append(n_frames)
                n_tes += 1
            n_frames += 1
    # draws, in a fixed order
    k_drop = int(round(spec.drop * n_tes))
    dropped = set(rng.choice(n_tes, size=k_drop, replace=False).tolist()) if k_drop else set()
    factors = np.maximum(1.0 + spec.depth_noise * rng.standard_normal(n_tes), MIN_DEPTH_FACTOR) if spec.depth_noise > 0 else None
    k_fp = int(round(spec.false_positives * n_tes)) if ok_frames else 0
    injections: dict[int, list[tuple[int, int]]] = defaultdict(list)  # target frame -> [(k, template te)]
    frame_arr = np.asarray(frame_of_te, dtype=np.int64)
    for k in range(k_fp):
        target = int(ok_frames[int(rng.integers(len(ok_frames)))])
        template = int(rng.integers(n_tes))
        for _ in range(16):  # prefer a template from another frame
            if frame_arr[template] != target:
                break
            template = int(rng.integers(n_tes))
        injections[target].append((k, template))
    wanted_templates = {tpl for lst in injections.values() for _, tpl in lst}

    templates: dict[int, tuple[str, dict]] = {}
    if wanted_templates:
        g = 0
        for f in files:
            for row in pq.read_table(f, columns=["frame_token", "tes"]).to_pylist():
                for te in row["tes"]:
                    if g in wanted_templates:
                        templates[g] = (row["frame_token"], te)
                    g += 1

    # pass 2: write
    dst.mkdir(parents=True, exist_ok=True)
    summary = CorruptionSummary(str(dst), asdict(spec), n_frames, n_tes, 0, 0, 0, 0, defaultdict(int))
    g = 0  # global element index
    fi = 0  # global frame index
    source_meta0 = read_shard_metadata(files[0])
    spec_blob = json.dumps(asdict(spec), sort_keys=True)
    for f in files:
        table = pq.read_table(f)
        meta = read_shard_metadata(f)
        rows = table.to_pylist()
        comp_rows = []
        for row in rows:
            kept, dropped_ids, noised_ids, facs, inj_ids, inj_from = [], [], [], [], [], []
            for te in row["tes"]:
                if g in dropped:
                    dropped_ids.append(te["te_id"])
                elif factors is not None:
                    center, how = ext.center(row["log"], te["camera"])
                    summary.camera_center_fits[how] += 1
                    kept.append(_noised(te, float(factors[g]), center, ext.lidar_rotation(row["log"], te["camera"])))
                    noised_ids.append(te["te_id"])
                    facs.append(float(factors[g]))
                else:
                    kept.append(te)
                g += 1
            for k, tpl in injections.get(fi, ()):
                tpl_frame, tpl_te = templates[tpl]
                fake = dict(tpl_te)
                fake["te_id"] = f"{INJECTED_PREFIX}{k}"
                kept.append(fake)
                inj_ids.append(fake["te_id"])
                inj_from.append(f"{tpl_frame}/{tpl_te['te_id']}")
            summary.dropped += len(dropped_ids)
            summary.noised += len(noised_ids)
            summary.injected += len(inj_ids)
            if dropped_ids or noised_ids or inj_ids:
                row["tes"] = kept
                row["num_tes"] = len(kept)
            summary.tes_out += row["num_tes"]
            comp_rows.append(
                CorruptionRow(
                    row["frame_token"], tuple(dropped_ids), tuple(noised_ids), tuple(facs), tuple(inj_ids), tuple(inj_from)
                )
            )
            fi += 1
        source_hash = meta.get("config_hash", "")
        new_hash = hashlib.sha256(f"{source_hash}\n{spec_blob}".encode()).hexdigest()[:16]
        extra = {"corruption": asdict(spec), "source_config_hash": source_hash}
        if "config" in meta:
            extra["config"] = meta["config"]
        shard_id = meta.get("shard_id", f.stem)
        write_records(
            dst / CORRUPTION_TABLE / f.name,
            comp_rows,
            schema_of(CorruptionRow),
            new_hash,
            shard_id,
            extra,
            CorruptionTable.schema_version,
        )
        write_records(
            dst / SHARD_DIR / f.name,
            rows,
            table.schema.remove_metadata(),
            new_hash,
            shard_id,
            extra,
            meta.get("schema_version", "1"),
        )
    summary.camera_center_fits = dict(summary.camera_center_fits)

    run_dir = files[0].parent.parent if files[0].parent.name == SHARD_DIR else None
    if run_dir is not None:
        for folder in sorted(
            p for p in run_dir.iterdir() if p.is_dir() and p.name not in (SHARD_DIR, CORRUPTION_TABLE, "report", "render")
        ):
            parquet = [p for p in folder.glob("*.parquet") if not p.name.startswith(".")]
            if parquet:  # another component table (navsim, topology): unchanged
                (dst / folder.name).mkdir(parents=True, exist_ok=True)
                for p in parquet:
                    shutil.copy2(p, dst / folder.name / p.name)
        source = RunFolder(run_dir)
        cfg = source.config_document() if source.has_config() else {"config": {}}
    else:
        cfg = {"config": {}}
    cfg["source_config_hash"] = cfg.get("config_hash", source_meta0.get("config_hash"))
    cfg["config_hash"] = hashlib.sha256(f"{cfg['source_config_hash']}\n{spec_blob}".encode()).hexdigest()[:16]
    cfg["corruption"] = {**asdict(spec), "source": str(src)}
    target = RunFolder(dst)
    target.write_config_document(cfg)
    target.write_json("corruption.json", summary.as_dict())
    return summary
