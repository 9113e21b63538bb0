#!/usr/bin/env bash
# Quick start, main job: set up .venv, reproduce the paper's example with and without FTC
# (out/reproduce/: figures 5-8 and the summary table), and render one episode (out/run/).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev
.venv/bin/cavftc reproduce --out out/reproduce
.venv/bin/cavftc run --gif --out out/run "$@"
