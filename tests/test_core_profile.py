"""The core profile: every te_label module imports without torch, Ray, Ultralytics, transformers or
open3d, which load only when a stage, backend or executor that needs them runs."""

import json
import os
import subprocess
import sys

HEAVY = ("torch", "torchvision", "ray", "ultralytics", "transformers", "sentence_transformers", "open3d", "cv2")
# the torch Dataset of the planner API: torch is its point (te_label.consumers.planner loads it on first use)
NEEDS_TORCH = {"te_label.consumers.planner.torch_data"}

CODE = r"""
import importlib, json, pkgutil, sys
import te_label
heavy, skip = json.loads(sys.argv[1]), set(json.loads(sys.argv[2]))
names = sorted(m.name for m in pkgutil.walk_packages(te_label.__path__, "te_label.") if m.name not in skip)
pulled = {}
for name in names:
    before = {h for h in heavy if h in sys.modules}
    importlib.import_module(name)
    new = sorted(h for h in heavy if h in sys.modules and h not in before)
    if new:
        pulled[name] = new
print(json.dumps({"modules": len(names), "pulled": pulled}))
"""


def test_every_module_imports_without_the_heavy_optional_packages():
    proc = subprocess.run(
        [sys.executable, "-c", CODE, json.dumps(HEAVY), json.dumps(sorted(NEEDS_TORCH))],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.splitlines()[-1])
    assert got["modules"] > 50 and got["pulled"] == {}, got["pulled"]


# A core install, simulated in a fresh interpreter: an import hook (sitecustomize) makes `import ultralytics`
# fail as it does when the package is absent. Nothing of te-label is replaced.
MISSING_ULTRALYTICS = """
import sys


class _Absent:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "ultralytics":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


sys.meta_path.insert(0, _Absent())
"""


def _cli_without_ultralytics(tmp_path, *argv: str) -> subprocess.CompletedProcess:
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(MISSING_ULTRALYTICS)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), *filter(None, [os.environ.get("PYTHONPATH")])]))
    return subprocess.run(
        [sys.executable, "-c", "from te_label.cli import main; main()", *argv],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )


def test_detect_without_the_models_extra_says_how_to_install_it(tmp_path):
    out = tmp_path / "boxes.jsonl"
    proc = _cli_without_ultralytics(tmp_path, "detect", "--dataroot", str(tmp_path), "--out", str(out))
    assert proc.returncode == 2, proc.stderr[-3000:]  # ConfigError, as docs/cli.md lists it
    assert "error: the YOLO detector needs Ultralytics and torch" in proc.stderr
    assert "pip install 'te-label[models]'" in proc.stderr and "No module named 'ultralytics'" in proc.stderr
    assert "Traceback" not in proc.stderr and "ModuleNotFoundError" not in proc.stderr
    assert not out.exists() and not out.with_name(out.name + ".partial").exists()


def test_train_detector_without_the_models_extra_fails_before_reading_the_annotations(tmp_path):
    out, empty = tmp_path / "det", tmp_path / "empty"
    empty.mkdir()
    # an empty sample folder: were the check after reading the annotations, the error would be about those
    proc = _cli_without_ultralytics(tmp_path, "train-detector", "--sample", str(empty), "--out", str(out), "--epochs", "1")
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "pip install 'te-label[models]'" in proc.stderr and "Traceback" not in proc.stderr
    assert "annotations:" not in proc.stderr
    assert not (out / "dataset").exists()
