#!/usr/bin/env bash
# Create the virtualenv and install everything te-label needs, system packages included.
# Idempotent; used by `make test`, `make demo` and CI.
set -euo pipefail
VENV=${1:-.venv}
PYTHON=${PYTHON:-python3}

# open3d (LiDAR clustering) needs libusb at import time.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "installing system package libusb-1.0-0"
    (apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1) || { apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null; }
  else
    echo "warning: libusb-1.0 is missing and cannot be installed here (needs root + apt-get); open3d features will not load" >&2
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  "$PYTHON" -m venv "$VENV"
fi
PIP="$VENV/bin/pip"
"$PIP" install -q --upgrade pip
# torch and torchvision together, pinned (constraints.txt), before anything that depends on them.
"$PIP" install -q -c constraints.txt torch torchvision
"$PIP" install -q -c constraints.txt -e ".[models,pointcloud,readers,ray,dev]"
echo "environment ready: $VENV"
