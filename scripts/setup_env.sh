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
for attempt in 1 2 3; do
  "$PIP" install -q --upgrade pip && break
  echo "pip upgrade failed (attempt $attempt of 3)" >&2
  sleep 5
done
RESUME=()
if "$PIP" install --help 2>/dev/null | grep -- --resume-retries >/dev/null; then
  RESUME=(--resume-retries 5) # pip 25.1 and newer
fi

# The pinned torch for x86_64 Linux is PyPI's CUDA build: ~3 GB of wheels to download and ~5.5 GB
# in the venv (PyPI has no CPU-only torch for x86_64, and PyPI's torchvision does not load beside
# a CPU torch from elsewhere). Say so up front when the disk cannot hold it, instead of pip's bare
# "No space left on device" half-way through; without pip's wheel cache the peak is ~6 GB.
if ! "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
  free_kb=$(df -Pk "$(dirname "$VENV")" | awk 'NR == 2 {print $4}')
  if [ -n "$free_kb" ] && [ "$free_kb" -lt $((12 * 1024 * 1024)) ]; then
    echo "note: $((free_kb / 1024)) MB free beside $VENV; installing without pip's wheel cache" >&2
    export PIP_NO_CACHE_DIR=1
    if [ "$free_kb" -lt $((7 * 1024 * 1024)) ]; then
      echo "warning: torch and its CUDA libraries need ~6 GB here, only $((free_kb / 1024)) MB are free: expect 'No space left on device'" >&2
    fi
  fi
fi

# pip resumes a broken download itself (--resume-retries); a whole install that still fails (a
# dropped connection, a registry hiccup) is tried again, up to three times.
pip_install() {
  local attempt
  for attempt in 1 2 3; do
    if "$PIP" install -q "${RESUME[@]}" "$@"; then
      return 0
    fi
    if [ "$attempt" -lt 3 ]; then
      echo "pip install $* failed (attempt $attempt of 3); trying again in 15 s" >&2
      sleep 15
    fi
  done
  echo "error: pip install $* failed three times" >&2
  return 1
}
# torch and torchvision together, pinned (constraints.txt), before anything that depends on them.
pip_install -c constraints.txt torch torchvision
pip_install -c constraints.txt -e ".[models,pointcloud,readers,ray,dev]"
echo "environment ready (full profile): $VENV"
