#!/usr/bin/env bash
# Create the virtualenv and install everything te-label needs, system packages included.
# Idempotent; used by `make test`, `make demo` and CI.
#
# TE_LABEL_PROFILE picks what is installed:
#   full (default)  every extra: models (torch, Ultralytics, transformers), pointcloud (open3d),
#                   readers (pandas, polars, duckdb), ray, dev
#   core            te-label and its dev tools only (`pip install -e '.[dev]'`): no torch, no Ray,
#                   no open3d; the core (foundation, io, lift, size-prior depth, pipeline,
#                   aggregation, consumers without torch) runs and `make test-fast` passes, the
#                   tests of the missing extras skip. E.g.
#                   TE_LABEL_PROFILE=core bash scripts/setup_env.sh /tmp/core-venv
#                   make test-fast VENV=/tmp/core-venv PROFILE=core
set -euo pipefail
VENV=${1:-.venv}
PYTHON=${PYTHON:-python3}
PROFILE=${TE_LABEL_PROFILE:-full}
case "$PROFILE" in
  full | core) ;;
  *) echo "error: TE_LABEL_PROFILE must be full or core, got '$PROFILE'" >&2; exit 2 ;;
esac

if [ "$PROFILE" = "core" ]; then
  if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV"
  fi
  "$VENV/bin/pip" install -q --upgrade pip
  "$VENV/bin/pip" install -q -e ".[dev]"
  echo "environment ready (core profile: no torch, Ray or open3d): $VENV"
  exit 0
fi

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
echo "environment ready (full profile): $VENV"
