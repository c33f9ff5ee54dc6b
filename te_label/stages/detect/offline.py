"""Ultralytics, offline by construction.

Import Ultralytics only through :func:`ultralytics_module` (or call :func:`ensure_offline`
before anything imports it). It sets, before the first import:

- ``YOLO_OFFLINE=1``: Ultralytics' import-time connectivity probe (a DNS lookup) is skipped, its
  ``ONLINE`` flag is False, so analytics events, update checks and auto-installs stay off;
- ``YOLO_CONFIG_DIR``: a writable folder of te-label's (``$TE_LABEL_CACHE_DIR/ultralytics``,
  default ``~/.cache/te-label/ultralytics``) unless the user set one, so the settings file is
  never written into the user's home configuration behind their back;
- a local font: matplotlib's DejaVuSans copied there as ``Arial.ttf`` and ``Arial.Unicode.ttf``,
  the names Ultralytics looks for before it downloads one (dataset checks, plots).

Two more download paths are closed when Ultralytics is imported here: the AMP check of CUDA
training (it fetches ``yolo26n.pt`` to compare FP16 with FP32) is replaced by a local decision,
and experiment-tracking integrations are switched off in the in-memory settings.

Ultralytics and torch come with the ``models`` extra: in a core install ``ultralytics_module``
raises ``ConfigError`` (exit 2) saying ``pip install 'te-label[models]'``, not a bare
ModuleNotFoundError.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path
from types import ModuleType

from te_label.foundation.errors import ConfigError

FONT_NAMES = ("Arial.ttf", "Arial.Unicode.ttf")
MODELS_EXTRA = "pip install 'te-label[models]'"
_MODELS_PACKAGES = ("ultralytics", "torch", "torchvision")  # importing Ultralytics imports torch
_INTEGRATIONS = ("clearml", "comet", "dvc", "mlflow", "raytune", "tensorboard", "wandb", "hub", "sync")
_done = False


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".te-label-probe-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
        return True
    except OSError:
        return False


def config_dir() -> Path:
    """The folder given to Ultralytics as ``YOLO_CONFIG_DIR`` (created; writable)."""
    if os.environ.get("YOLO_CONFIG_DIR"):
        return Path(os.environ["YOLO_CONFIG_DIR"]).expanduser()
    base = os.environ.get("TE_LABEL_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache", "te-label"
    )
    folder = Path(base).expanduser() / "ultralytics"
    if not _writable(folder):
        folder = Path(tempfile.mkdtemp(prefix="te-label-ultralytics-"))
    return folder


def _install_font(settings_dir: Path) -> None:
    import matplotlib

    src = Path(matplotlib.__file__).parent / "mpl-data" / "fonts" / "ttf" / "DejaVuSans.ttf"
    settings_dir.mkdir(parents=True, exist_ok=True)
    for name in FONT_NAMES:
        dst = settings_dir / name
        if not dst.exists() and src.is_file():
            tmp = settings_dir / f".{name}.{os.getpid()}.tmp"
            shutil.copyfile(src, tmp)
            os.replace(tmp, dst)


def ensure_offline() -> None:
    """Set Ultralytics' offline environment and local font; idempotent. Call before importing it."""
    global _done
    if _done:
        return
    os.environ["YOLO_OFFLINE"] = "1"
    folder = config_dir()
    os.environ["YOLO_CONFIG_DIR"] = str(folder)
    # Ultralytics' USER_CONFIG_DIR is YOLO_CONFIG_DIR/Ultralytics; fonts are looked up there
    _install_font(folder / "Ultralytics")
    if "ultralytics" in sys.modules:  # imported by someone else first: make its flags offline too
        _patch(sys.modules["ultralytics"])
    _done = True


def _local_check_amp(model) -> bool:  # noqa: ANN001 - Ultralytics' signature
    """AMP on CUDA without Ultralytics' download of yolo26n.pt for its FP16/FP32 comparison."""
    try:
        return next(model.parameters()).device.type == "cuda"
    except StopIteration:
        return False


def _patch(ultralytics: ModuleType) -> None:
    import importlib

    utils = importlib.import_module("ultralytics.utils")
    utils.ONLINE = False
    for name in ("ultralytics.utils.checks", "ultralytics.utils.events", "ultralytics.hub.utils"):
        mod = sys.modules.get(name)
        if mod is not None and hasattr(mod, "ONLINE"):
            mod.ONLINE = False
    settings = utils.SETTINGS
    for key in _INTEGRATIONS:
        if key in settings:
            dict.__setitem__(settings, key, False)  # in memory only: the user's settings file is untouched
    trainer = importlib.import_module("ultralytics.engine.trainer")
    trainer.check_amp = _local_check_amp


def ultralytics_module(purpose: str = "the YOLO detector") -> ModuleType:
    """``import ultralytics`` after :func:`ensure_offline`, with the download paths closed.

    ConfigError naming ``purpose`` and the ``models`` extra when Ultralytics or torch is not installed.
    """
    ensure_offline()
    try:
        import ultralytics
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] not in _MODELS_PACKAGES:
            raise  # another missing module: a broken install, shown as it is
        raise ConfigError(
            f"{purpose} needs Ultralytics and torch, which this install lacks (they come with the models extra): "
            f"{MODELS_EXTRA} ({exc})"
        ) from None

    _patch(ultralytics)
    return ultralytics
