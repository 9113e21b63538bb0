#!/usr/bin/env bash
# Quick start, main job: set up .venv and run the paper's example (writes out/run/).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev
.venv/bin/cavftc run --gif "$@"
