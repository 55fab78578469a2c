#!/usr/bin/env bash
# The main job on a fresh machine: set-up, then run telestitch (arguments are passed on).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup.sh"
cd "$ROOT"
if [ "$#" -eq 0 ]; then
    # Until the live service lands: align the embedded demo rig and write a report.
    mkdir -p out
    set -- align --demo pano_level -o out/model.npz --report out/report.png
fi
exec "$VENV/bin/telestitch" "$@"
