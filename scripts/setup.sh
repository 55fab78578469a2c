#!/usr/bin/env bash
# Idempotent set-up on a fresh machine: system packages (when root), a virtual environment in
# .venv and the package installed into it. Sourced by run.sh and test.sh.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PYTHON="${PYTHON:-python3}"

# System packages for the test suite (real browser, real RTSP server, ffmpeg tools).
# Only installed when asked for (TELESTITCH_SYSTEM_PACKAGES) and when we are root.
apt_install() {
    local missing=()
    for pkg in "$@"; do
        dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
    done
    if [ "${#missing[@]}" -gt 0 ]; then
        if [ "$(id -u)" -ne 0 ]; then
            echo "setup: please install (as root): apt-get install ${missing[*]}" >&2
            return 1
        fi
        echo "setup: installing system packages: ${missing[*]}"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
    fi
}
if [ -n "${TELESTITCH_SYSTEM_PACKAGES:-}" ]; then
    # shellcheck disable=SC2086
    apt_install $TELESTITCH_SYSTEM_PACKAGES
fi

if [ ! -x "$VENV/bin/python" ]; then
    echo "setup: creating $VENV"
    "$PYTHON" -m venv "$VENV"
fi
STAMP="$VENV/.telestitch-installed"
if [ ! -f "$STAMP" ] || [ "$ROOT/pyproject.toml" -nt "$STAMP" ]; then
    echo "setup: installing telestitch and its dependencies into $VENV"
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    "$VENV/bin/python" -m pip install --quiet -e "$ROOT[${TELESTITCH_EXTRAS:-test}]"
    touch "$STAMP"
fi
