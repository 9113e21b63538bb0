#!/usr/bin/env bash
# Quick start, tests: set up .venv with every extra, lint, and run the whole test suite; then the RLlib test
# in its own venv (scripts/test_rllib.sh: RLlib's gymnasium pin cannot share .venv).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev,sumo,highway,rl,marl,ray,docs
.venv/bin/ruff check .
set +e
.venv/bin/python -m pytest "$@"
code=$?
set -e
if [ "$code" -eq 5 ]; then
  echo "scripts/test.sh: pytest collected no tests; that is a failure" >&2
  exit 1
fi
if [ "$code" -ne 0 ] || [ "$#" -ne 0 ]; then  # a failure, or a chosen subset: the RLlib run is not wanted
  exit "$code"
fi
bash scripts/test_rllib.sh
