#!/usr/bin/env bash
# Create .venv (if needed) and install cavftc with the extras given as arguments, pinned by
# constraints.txt (which also pins torch to the CPU build: never a multi-GB CUDA download).
# Re-running is cheap: nothing is reinstalled while pyproject.toml and constraints.txt are unchanged.
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-dev}"
py="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$py" -m venv .venv
fi
stamp=".venv/.cavftc-installed-$(cat pyproject.toml constraints.txt | sha256sum | cut -c1-16)-${extras//,/_}"
if [ ! -f "$stamp" ]; then
  .venv/bin/python -m pip install --quiet --disable-pip-version-check --upgrade pip
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -c constraints.txt -e ".[${extras}]"
  .venv/bin/cavftc warmup  # compile and cache the numba kernels once (about 1.5 min), not in the first run
  rm -f .venv/.cavftc-installed-*
  touch "$stamp"
fi
