#!/usr/bin/env bash
# One-command set-up: system library for open3d, .venv in the repository, pinned packages, then a job.
#   bash scripts/setup.sh demo    # install, then run the embedded demo (synthetic world, end to end)
#   bash scripts/setup.sh test    # install, then run the whole test suite
#   bash scripts/setup.sh         # install only
# Sourcing the file (`source scripts/setup.sh`) only defines the functions below and sets the same shell
# options as a run (set -euo pipefail): tests/test_setup_script.py checks them that way.
set -euo pipefail
log() { printf '[setup] %s\n' "$*"; }

# have_system_lib SONAME: succeed when the dynamic linker can find SONAME (e.g. libusb-1.0.so.0).
# ldconfig's cache is captured in full before it is searched: `ldconfig -p | grep -q` under pipefail fails
# whenever grep exits at the first match and ldconfig then dies of SIGPIPE, i.e. often when the library IS
# there. ldconfig is looked up on PATH and then in /sbin, /usr/sbin (a non-root user's PATH on Debian has
# neither). Without a usable cache the library directories in LIB_DIRS (default: the usual system ones) are
# searched for the file instead.
have_system_lib() {
  local soname=$1 ldconfig_bin="" cache="" dir
  ldconfig_bin=$(command -v ldconfig 2>/dev/null) || ldconfig_bin=""
  if [ -z "$ldconfig_bin" ]; then
    for dir in /sbin /usr/sbin; do
      if [ -x "$dir/ldconfig" ]; then ldconfig_bin="$dir/ldconfig"; break; fi
    done
  fi
  if [ -n "$ldconfig_bin" ]; then
    cache=$("$ldconfig_bin" -p 2>/dev/null) || cache=""
  fi
  if [ -n "$cache" ]; then
    case "$cache" in
      *"$soname "* | *"/$soname"*) return 0 ;;
      *) return 1 ;;
    esac
  fi
  for dir in ${LIB_DIRS:-/lib /usr/lib /lib/*-linux-gnu* /usr/lib/*-linux-gnu* /lib64 /usr/lib64 /usr/local/lib}; do
    if [ -e "$dir/$soname" ]; then return 0; fi
  done
  return 1
}

# ensure_libusb: install Debian's libusb-1.0-0 (open3d links against libusb-1.0 at import time) only when
# the library is really missing, and say so; a clear error when it is missing and cannot be installed.
# APT_GET (default apt-get) names the installer.
ensure_libusb() {
  local apt=${APT_GET:-apt-get} sudo=""
  if have_system_lib libusb-1.0.so.0; then
    return 0
  fi
  if ! command -v "$apt" >/dev/null 2>&1; then
    echo "[setup] error: open3d needs the system library libusb-1.0, which is missing, and there is no apt-get here; install libusb-1.0 with your system's package manager" >&2
    return 1
  fi
  if [ "$(id -u)" -ne 0 ]; then
    if ! command -v sudo >/dev/null 2>&1; then
      echo "[setup] error: open3d needs the system library libusb-1.0, which is missing, and installing it needs root (no sudo here); as root: apt-get install libusb-1.0-0" >&2
      return 1
    fi
    sudo=sudo
  fi
  log "open3d needs the system library libusb-1.0, which is missing: installing Debian package libusb-1.0-0${sudo:+ (with sudo)}"
  $sudo "$apt" update -qq && $sudo "$apt" install -y -qq libusb-1.0-0 >/dev/null \
    || { echo "[setup] error: '$apt install libusb-1.0-0' failed (see above); install libusb-1.0 yourself" >&2; return 1; }
  if ! have_system_lib libusb-1.0.so.0; then
    echo "[setup] error: libusb-1.0-0 was installed but libusb-1.0.so.0 is still not found by the dynamic linker" >&2
    return 1
  fi
  log "installed libusb-1.0-0"
}

# Sourced (tests): the functions only.
if [ "${BASH_SOURCE[0]}" != "$0" ]; then
  return 0
fi

cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  echo "[setup] error: Python >= 3.11 is needed (found: $("$PYTHON" --version 2>&1)); set PYTHON=/path/to/python3.11" >&2
  exit 1
fi

ensure_libusb || exit 1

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
