#!/usr/bin/env bash
# The RLlib test in its own venv, .venv-rllib: every ray[rllib] release pins gymnasium exactly (2.61: 1.2.2)
# against constraints.txt's 1.4.0, so RLlib cannot live in .venv.  Pinned by constraints-rllib.txt;
# re-running is cheap (nothing is reinstalled while pyproject.toml and the pins are unchanged).
set -euo pipefail
cd "$(dirname "$0")/.."
py="${PYTHON:-python3}"
if [ ! -x .venv-rllib/bin/python ]; then
  "$py" -m venv .venv-rllib
fi
stamp=".venv-rllib/.cavftc-installed-$(cat pyproject.toml constraints-rllib.txt | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ]; then
  .venv-rllib/bin/python -m pip install --quiet --disable-pip-version-check --upgrade pip
  .venv-rllib/bin/python -m pip install --quiet --disable-pip-version-check -c constraints-rllib.txt -e ".[dev]" \
    "ray[rllib]==2.61.0" "torch==2.13.0"
  rm -f .venv-rllib/.cavftc-installed-*
  touch "$stamp"
fi
exec .venv-rllib/bin/python -m pytest -p no:cacheprovider tests/test_rllib.py "$@"
