#!/usr/bin/env bash
# Nightly-style run of the slow tests (the long sweeps the default suite leaves out, marked
# @pytest.mark.slow): scripts/test.sh (same set-up, ruff, and "no tests collected" is a failure)
# with `-m slow`, which replaces the default `-m 'not slow'`. Extra arguments go to pytest.
set -euo pipefail
exec bash "$(dirname "$0")/test.sh" -m slow "$@"
