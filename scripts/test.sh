#!/usr/bin/env bash
# The whole test suite on a fresh machine: set-up, lint, tests. Used by CI (.ci/run).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export TELESTITCH_EXTRAS=test
source "$ROOT/scripts/setup.sh"
cd "$ROOT"
"$VENV/bin/ruff" check .
"$VENV/bin/ruff" format --check stitching server tests
"$VENV/bin/python" -m pytest "$@"
