#!/usr/bin/env bash
# The main job on a fresh machine: set-up, then run telestitch (arguments are passed on).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup.sh"
cd "$ROOT"
if [ "$#" -eq 0 ]; then
    # The live service; with no camera configured it runs the embedded demo.
    set -- serve
fi
exec "$VENV/bin/telestitch" "$@"
