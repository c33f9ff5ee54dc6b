"""The core profile: every te_label module imports without torch, Ray, Ultralytics, transformers or
open3d, which load only when a stage, backend or executor that needs them runs."""

import json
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
