"""The run folder: one class owns its layout, its configuration file and how its dataset is opened.

A run folder (``te-label run --out RUN``) holds::

    RUN/config.json          the run's configuration (``{"config_hash", "config", "inputs"}``), written by the runner
    RUN/run.json             the run summary (``run.<i>-of-<N>.json`` for a ``--shard i/N`` slice)
    RUN/shards/*.parquet     the frames shards (one row per frame)
    RUN/<component>/         per-frame component tables (``topology/``, ``navsim/``), one file per shard
    RUN/aggregate/           the multi-frame aggregation (``te-label aggregate``)
    RUN/fusion/<method>/     re-lifts of the run with another fusion method (``te-label eval-3d --fusion``)
    RUN/report/, RUN/render/ human tooling output
    RUN/.te-label.lock       held (flock) by the run labelling the folder (te_label.pipeline.folder_guard)

Every module that reads or writes one of these goes through ``RunFolder``, so the layout and the
rules for reading it back (a missing or unreadable configuration, the dataset's default camera,
the NAVSIM selection) are decided once.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path
from typing import Any, Mapping, Optional

from te_label.foundation.errors import ConfigError, OutputError
from te_label.io.datasets import DatasetAdapter
from te_label.io.shards.reader import SHARD_DIR, shard_files
from te_label.io.shards.writer import TMP_SUFFIX
from te_label.pipeline.config import RunConfig, load_config
from te_label.pipeline.sources import open_dataset

CONFIG_FILE = "config.json"
SUMMARY_FILE = "run.json"
AGGREGATE_DIR = "aggregate"
TOPOLOGY_DIR = "topology"
FUSION_DIR = "fusion"
REPORT_DIR = "report"
RENDER_DIR = "render"


class RunFolder:
    """A run folder, given as itself or as its ``shards/`` folder."""

    def __init__(self, path: str | Path) -> None:
        p = Path(path)
        self.path = p.parent if p.name == SHARD_DIR else p

    def __repr__(self) -> str:
        return f"RunFolder({str(self.path)!r})"

    # -- layout ---------------------------------------------------------------------------------
    @property
    def config_path(self) -> Path:
        return self.path / CONFIG_FILE

    @property
    def shards_dir(self) -> Path:
        return self.path / SHARD_DIR

    def table_dir(self, name: str) -> Path:
        """The folder of a per-shard table other than the frames (``topology``, ``navsim``, ``aggregate``)."""
        return self.path / name

    def fusion_dir(self, method: str) -> Path:
        return self.path / FUSION_DIR / method

    def summary_path(self, slice_i: int = 0, slice_n: int = 1) -> Path:
        return self.path / (SUMMARY_FILE if slice_n == 1 else f"run.{slice_i}-of-{slice_n}.json")

    # -- the configuration ----------------------------------------------------------------------
    def has_config(self) -> bool:
        return self.config_path.is_file()

    def config_document(self) -> dict[str, Any]:
        """``config.json`` as written (``{"config_hash", "config", ...}``); OutputError when absent or unreadable."""
        path = self.config_path
        if not path.is_file():
            raise OutputError(f"{self.path} has no {CONFIG_FILE} (the run's configuration, written by te-label run)")
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise OutputError(f"{path} cannot be read: {exc}") from None
        if not isinstance(doc, dict):
            raise OutputError(f"{path} does not hold a JSON object")
        return doc

    def config_values(self) -> dict[str, Any]:
        """The run's configuration as a mapping (``{}`` when the folder has no config.json)."""
        if not self.has_config():
            return {}
        values = self.config_document().get("config") or {}
        if not isinstance(values, dict):
            raise OutputError(f"{self.config_path}: 'config' is not a JSON object")
        return values

    def config(self) -> RunConfig:
        """The run's configuration as a typed, validated ``RunConfig``."""
        if not self.has_config():
            self.config_document()  # raises the OutputError that names the missing file
        values = dict(self.config_values())
        values.setdefault("out", str(self.path))
        try:
            return load_config(None, values)
        except ConfigError as exc:
            raise OutputError(f"{self.config_path}: {exc}") from None

    def config_hash(self) -> Optional[str]:
        return self.config_document().get("config_hash") if self.has_config() else None

    def write_config(self, cfg: RunConfig, config_hash: str, inputs: Optional[Mapping[str, str]] = None) -> None:
        """``inputs``: what the options point at, identified (``folder_guard.input_identity``; not in the hash)."""
        doc: dict[str, Any] = {"config_hash": config_hash, "config": cfg.to_dict()}
        if inputs is not None:
            doc["inputs"] = dict(inputs)
        self.write_config_document(doc)

    def write_config_document(self, doc: Mapping[str, Any]) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        self.write_json(CONFIG_FILE, doc)

    # -- the summary ----------------------------------------------------------------------------
    def write_summary(self, summary: Mapping[str, Any], slice_i: int = 0, slice_n: int = 1) -> Path:
        path = self.summary_path(slice_i, slice_n)
        self.write_json(path.name, summary, default=str)
        return path

    def read_summary(self) -> dict[str, Any]:
        """``run.json`` (``{}`` when absent or unreadable: it only informs)."""
        try:
            doc = json.loads(self.summary_path().read_text())
        except (OSError, ValueError):
            return {}
        return doc if isinstance(doc, dict) else {}

    # -- tables ---------------------------------------------------------------------------------
    def shard_files(self) -> list[Path]:
        """The frames shards, sorted (``[]`` when none)."""
        return shard_files(self.shards_dir) if self.shards_dir.is_dir() else []

    def require_shards(self) -> list[Path]:
        """The frames shards; OutputError when there are none (the post-passes need a labelled run)."""
        files = self.shard_files()
        if not files:
            raise OutputError(f"no frames shards in {self.shards_dir} (label the dataset first: te-label run)")
        return files

    def table_files(self, name: str) -> list[Path]:
        """The files of a side table (``topology``, ``navsim``, ``aggregate``), sorted (``[]`` when none)."""
        folder = self.table_dir(name)
        return sorted(p for p in folder.glob("*.parquet") if not p.name.startswith(".")) if folder.is_dir() else []

    # -- the dataset ----------------------------------------------------------------------------
    def open_dataset(self, **selection: Any) -> DatasetAdapter:
        """The run's dataset, opened as the run opened it (dataset, dataroot, version, cameras, scenes, NAVSIM
        logs/tokens; the adapter's own front camera when the run named none). ``selection`` narrows it
        (e.g. ``scenes=``). ConfigError when the configuration names no dataroot; the adapter's errors as they are.
        """
        cfg = self.config_values()
        if not cfg.get("dataroot"):
            raise ConfigError(f"{self.config_path} names no dataroot")
        return open_dataset(
            cfg.get("dataset", "nuscenes"),
            cfg["dataroot"],
            version=cfg.get("version"),
            cameras=cfg.get("cameras"),
            scenes=selection.pop("scenes", cfg.get("scenes")),
            logs=selection.pop("logs", cfg.get("logs")),
            tokens=cfg.get("tokens"),
            subset=cfg.get("subset"),
            **selection,
        )

    # -- writing --------------------------------------------------------------------------------
    def write_json(self, name: str, doc: Mapping[str, Any], default: Any = None) -> Path:
        """Write ``RUN/<name>`` atomically (a temporary file, then a rename)."""
        path = self.path / name
        tmp = path.parent / f".{path.name}.{socket.gethostname()}-{os.getpid()}{TMP_SUFFIX}"
        try:
            tmp.write_text(json.dumps(doc, indent=2, default=default) + "\n")
            os.replace(tmp, path)
        finally:  # a full disk must not leave the temporary file behind
            tmp.unlink(missing_ok=True)
        return path
