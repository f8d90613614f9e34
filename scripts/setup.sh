#!/usr/bin/env bash
# One-command set-up: system library for open3d, .venv in the repository, pinned packages, then a job.
#   bash scripts/setup.sh demo    # install, then run the embedded demo (synthetic world, end to end)
#   bash scripts/setup.sh test    # install, then run the whole test suite
#   bash scripts/setup.sh         # install only
set -euo pipefail
cd "$(dirname "$0")/.."
log() { printf '[setup] %s\n' "$*"; }

PYTHON=${PYTHON:-python3}
if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  echo "[setup] error: Python >= 3.11 is needed (found: $("$PYTHON" --version 2>&1)); set PYTHON=/path/to/python3.11" >&2
  exit 1
fi

# open3d links against libusb-1.0 at import time; Debian ships it as libusb-1.0-0.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  log "open3d needs the system library libusb-1.0, which is missing: installing Debian package libusb-1.0-0"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  if command -v apt-get >/dev/null 2>&1; then
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "[setup] error: no apt-get here; install libusb-1.0 with your system's package manager" >&2
    exit 1
  fi
fi

if [ ! -x .venv/bin/python ]; then
  log "creating .venv"
  "$PYTHON" -m venv .venv
fi
# torch==2.13.0 resolves to the CPU build; constraints.txt pins every transitive package as tested.
log "installing dinovo-slam and its pinned dependencies into .venv (first time: a few minutes)"
.venv/bin/python -m pip install -q --disable-pip-version-check -c constraints.txt -e ".[test]"
.venv/bin/python -c "import dinovo_slam, torch, gtsam, open3d, cv2" \
  || { echo "[setup] error: the installed packages do not import (see above)" >&2; exit 1; }

case "${1:-}" in
  demo) shift; log "running: dinovo demo $*"; exec .venv/bin/dinovo demo "$@" ;;
  test) shift; log "running the test suite"; exec .venv/bin/python -m pytest -q "$@" ;;
  "") log "done: .venv is ready (.venv/bin/dinovo --help)" ;;
  *) echo "[setup] unknown job '$1' (use: demo | test)" >&2; exit 2 ;;
esac
