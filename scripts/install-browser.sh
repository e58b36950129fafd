#!/usr/bin/env bash
# Install the headless browser the viewer tests drive (tests/test_viewer.py): Debian's chromium and
# chromium-driver. A no-op when both are already on PATH; otherwise one quiet apt-get (root, or sudo when present).
# --no-install-recommends matters: without it apt pulls in (and upgrades) far more than the browser.
set -euo pipefail
if command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; then
    exit 0
fi
SUDO=""
if [ "$(id -u)" != 0 ]; then
    command -v sudo >/dev/null 2>&1 || { echo "install-browser.sh: need root or sudo to install chromium" >&2; exit 1; }
    SUDO="sudo"
fi
$SUDO apt-get update -qq >/dev/null
$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium chromium-driver >/dev/null
command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1 || {
    echo "install-browser.sh: chromium or chromedriver still missing after apt-get" >&2
    exit 1
}
