#!/usr/bin/env bash
# Sets up everything inaf-batch needs on a fresh Debian/Ubuntu machine: the system libraries Open3D
# loads, a virtualenv at .venv in the repository root, and the package in editable mode.
# Usage: scripts/setup.sh [--test] [--bench]
set -euo pipefail
cd "$(dirname "$0")/.."

extras="test"
for arg in "$@"; do
  case "$arg" in
    --bench) extras="test,bench" ;;
  esac
done

need_apt=0
for lib in libusb-1.0.so.0 libgomp.so.1; do
  ldconfig -p 2>/dev/null | grep -q "$lib" || need_apt=1
done
if [ "$need_apt" = 1 ]; then
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 libgomp1 >/dev/null
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
[ -x .venv/bin/python ] || "$PY" -m venv .venv
# The install is editable, so code changes need no reinstall: pip runs again only when this script,
# pyproject.toml or the extras change (the stamp holds their digest), which saves ~10 s a run.
stamp=.venv/.inaf-setup
wanted="$(cat scripts/setup.sh pyproject.toml | sha256sum | cut -d' ' -f1) ${extras}"
if [ "$(cat "$stamp" 2>/dev/null)" != "$wanted" ] || ! .venv/bin/python -c "import inaf_batch" 2>/dev/null; then
  rm -f "$stamp"
  .venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip 2>/dev/null
  # torch first and pinned: its CPU build; anything unpinned would pull a multi-GB CUDA build.
  .venv/bin/python -m pip install -q --disable-pip-version-check "torch==2.13.0" 2>&1 | grep -v "^WARNING: Location" || true
  .venv/bin/python -m pip install -q --disable-pip-version-check -e ".[${extras}]" 2>&1 | grep -v "^WARNING: Location" || true
  .venv/bin/python -c "import inaf_batch, open3d, gtsam, torch" || { echo "setup: the install did not complete" >&2; exit 1; }
  echo "$wanted" > "$stamp"
fi
