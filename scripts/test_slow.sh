#!/usr/bin/env bash
# Nightly-style run of the slow tests (the long sweeps the default suite leaves out, marked
# @pytest.mark.slow): set up .venv as scripts/test.sh does and run `pytest -m slow`.
# Extra arguments go to pytest (e.g. `scripts/test_slow.sh -x`); `-m "slow or not slow"` runs everything.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev,sumo,bench,rl,marl  # the extras of scripts/test.sh (other extras would reinstall)
set +e
.venv/bin/python -m pytest -m slow "$@"
code=$?
set -e
if [ "$code" -eq 5 ]; then
  echo "scripts/test_slow.sh: pytest collected no slow tests; that is a failure" >&2
  exit 1
fi
exit "$code"
