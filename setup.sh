#!/usr/bin/env bash
# One-time set-up: a local virtual environment (.venv) with the project and its
# pinned dependencies. Safe to re-run; pip's cache makes later runs fast.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
# torch first, pinned: the CPU build of exactly this release is what we test with
.venv/bin/python -m pip install --disable-pip-version-check -q "torch==2.13.0"
.venv/bin/python -m pip install --disable-pip-version-check -q -e ".[blender,test]"
