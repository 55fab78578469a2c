#!/usr/bin/env bash
# The whole test suite on a fresh machine: set-up, lint, tests. Used by CI (.ci/run).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export TELESTITCH_EXTRAS=test
# Real browser (WebRTC tests), a real RTSP server (GStreamer, run by the system python3), a
# real TURN server (coturn) and a real SFU (Janus) for the network tests.
export TELESTITCH_SYSTEM_PACKAGES="${TELESTITCH_SYSTEM_PACKAGES:-chromium python3-gi gir1.2-gstreamer-1.0 gir1.2-gst-rtsp-server-1.0 gstreamer1.0-plugins-base gstreamer1.0-plugins-good gstreamer1.0-plugins-ugly gstreamer1.0-libav coturn janus pulseaudio libasound2-plugins}"
source "$ROOT/scripts/setup.sh"
cd "$ROOT"
"$VENV/bin/ruff" check .
"$VENV/bin/ruff" format --check stitching server bench tests
"$VENV/bin/python" -m pytest "$@"
