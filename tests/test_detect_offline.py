"""No network during detect, train and eval: an audit hook in a fresh interpreter refuses DNS and
internet connects, and te-label's own offline setup (not the test's environment) keeps Ultralytics
from trying."""

import json
import os
import subprocess
import sys

import pytest
from conftest import REPO, need

HOOKED = r"""
import json, socket, sys
events = []

def hook(event, args):
    if event in ("socket.getaddrinfo", "socket.gethostbyname", "socket.gethostbyname_ex", "socket.gethostbyaddr"):
        events.append(f"{event} {args[0]!r}")
        raise OSError(f"network refused by the test: {event} {args[0]!r}")
    if event == "socket.connect":
        sock, address = args
        if sock.family in (socket.AF_INET, socket.AF_INET6):
            events.append(f"{event} {address!r}")
            raise OSError(f"network refused by the test: connect {address!r}")

sys.addaudithook(hook)
from te_label.cli import app

codes = []
for argv in json.loads(sys.argv[1]):
    try:
        codes.append(app(args=argv, prog_name="te-label", standalone_mode=False))
    except SystemExit as exc:
        codes.append(exc.code)
print("RESULT " + json.dumps({"events": events, "codes": codes}))
"""


@pytest.mark.slow  # trains a detector (one epoch) in a fresh interpreter
def test_no_socket_during_train_detect_and_eval(sample6, tmp_path):
    need("torch", "ultralytics", extra="models")
    train_out, boxes, report = tmp_path / "train", tmp_path / "boxes.jsonl", tmp_path / "eval.json"
    commands = [
        [
            "train-detector",
            "--sample",
            str(sample6),
            "--out",
            str(train_out),
            "--model",
            "yolo26n.yaml",
            "--epochs",
            "1",
            "--crop",
            "64",
            "--imgsz",
            "64",
            "--batch",
            "8",
            "--val-fraction",
            "0",
            "--workers",
            "0",
            "--background-crops",
            "0",
            "--pseudo-epochs",
            "1",
            "--pseudo-conf",
            "0.5",
        ],  # the dataset check asks for the font
        [
            "detect",
            "--dataroot",
            str(sample6 / "nuscenes"),
            "--model",
            str(train_out / "model.pt"),
            "--out",
            str(boxes),
            "--imgsz",
            "320",
            "--limit",
            "2",
            "--tta-scales",
            "0.7,1.0,1.4",
            "--no-progress",
        ],
        ["eval-detect", str(boxes), "--truth", str(sample6 / "truth.parquet"), "--json", str(report)],
        # the built-in detector (the default when no model is named)
        [
            "detect",
            "--dataroot",
            str(sample6 / "nuscenes"),
            "--out",
            str(tmp_path / "builtin.jsonl"),
            "--imgsz",
            "320",
            "--limit",
            "1",
            "--no-progress",
        ],
    ]
    env = {k: v for k, v in os.environ.items() if not k.startswith("YOLO_")}  # te-label must set them itself
    env["XDG_CACHE_HOME"] = str(tmp_path / "cache")
    env["HOME"] = str(tmp_path / "home")
    proc = subprocess.run(
        [sys.executable, "-c", HOOKED, json.dumps(commands)], capture_output=True, text=True, timeout=600, env=env, cwd=REPO
    )
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads(lines[-1][len("RESULT ") :])
    assert result["events"] == [], result["events"]
    assert result["codes"] == [0, 0, 0, 0], proc.stderr[-3000:]
    assert (train_out / "model.pt").is_file() and boxes.is_file() and report.is_file() and (tmp_path / "builtin.jsonl").is_file()
    rounds = json.loads((train_out / "train_report.json").read_text())["rounds"]
    assert [r["name"] for r in rounds] == ["round1", "round2"]  # the pseudo-label round ran
    # the offline setup: config dir under the cache, with a local font, and no settings in the home folder
    cfg = tmp_path / "cache" / "te-label" / "ultralytics"
    assert (cfg / "Ultralytics" / "Arial.ttf").is_file() and (cfg / "Ultralytics" / "settings.json").is_file()
    assert not (tmp_path / "home" / ".config" / "Ultralytics").exists()
