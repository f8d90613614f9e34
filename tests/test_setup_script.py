"""scripts/setup.sh's system-library check, sourced (only its functions), never the full set-up.

The old check, `ldconfig -p | grep -q libusb-1.0.so.0` under `set -o pipefail`, failed now and then when the
library WAS installed (grep exits at its first match, ldconfig dies of SIGPIPE), so set-up ran apt-get on
machines that had everything. These tests run the check many times on this machine and in fake environments
(a fake `ldconfig`, `apt-get` and `sudo` first on PATH).
"""
from __future__ import annotations

import ctypes.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

SETUP = Path(__file__).resolve().parents[1] / "scripts" / "setup.sh"
SONAME = "libusb-1.0.so.0"


def bash(script: str, path_prefix: Path | None = None, **env: str) -> subprocess.CompletedProcess:
    """Run `script` in bash after sourcing setup.sh (which also turns on `set -euo pipefail`)."""
    e = dict(os.environ, **env)
    if path_prefix is not None:
        e["PATH"] = f"{path_prefix}{os.pathsep}{e['PATH']}"
    return subprocess.run(["bash", "-c", f'source "{SETUP}"\n{script}'], env=e, capture_output=True, text=True,
                          timeout=60)


def fake_tool(folder: Path, name: str, body: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    f = folder / name
    f.write_text("#!/bin/sh\n" + body + "\n")
    f.chmod(0o755)


def libusb_installed() -> bool:
    return ctypes.util.find_library("usb-1.0") is not None


def test_sourcing_defines_the_functions_and_runs_nothing():
    res = bash("type have_system_lib >/dev/null && type ensure_libusb >/dev/null && echo defined")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "defined" and res.stderr == ""


@pytest.mark.skipif(not libusb_installed(), reason="libusb-1.0 is not installed on this machine")
def test_installed_library_is_reported_present_every_time():
    """30 checks in a row under pipefail: every one must say present (the old pipe failed now and then)."""
    res = bash(f'for i in $(seq 30); do if have_system_lib {SONAME}; then echo present; else echo missing; fi; done')
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["present"] * 30


@pytest.mark.skipif(not libusb_installed(), reason="libusb-1.0 is not installed on this machine")
def test_ensure_libusb_installs_nothing_when_present(tmp_path):
    fake_tool(tmp_path / "bin", "apt-get", f'echo "$@" >> "{tmp_path}/apt-calls"')
    res = bash("for i in $(seq 10); do ensure_libusb; done; echo ok", tmp_path / "bin")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok" and res.stderr == ""
    assert not (tmp_path / "apt-calls").exists()


def test_library_missing_from_the_ldconfig_cache_is_reported_missing(tmp_path):
    fake_tool(tmp_path / "bin", "ldconfig", 'echo "1 libs found in cache \\`/etc/ld.so.cache\'"\n'
              'printf "\\tlibc.so.6 (libc6,x86-64) => /lib/x86_64-linux-gnu/libc.so.6\\n"')
    res = bash(f"have_system_lib {SONAME} && echo present || echo missing", tmp_path / "bin")
    assert res.stdout.strip() == "missing", res.stderr
    res = bash("have_system_lib libc.so.6 && echo present || echo missing", tmp_path / "bin")
    assert res.stdout.strip() == "present", res.stderr


def test_unknown_library_is_reported_missing():
    res = bash("have_system_lib libdinovo-no-such-library.so.7 && echo present || echo missing")
    assert res.stdout.strip() == "missing", res.stderr


def test_without_a_usable_ldconfig_the_library_folders_are_searched(tmp_path):
    fake_tool(tmp_path / "bin", "ldconfig", "exit 1")
    libs = tmp_path / "lib"
    libs.mkdir()
    check = f"have_system_lib {SONAME} && echo present || echo missing"
    assert bash(check, tmp_path / "bin", LIB_DIRS=str(libs)).stdout.strip() == "missing"
    (libs / SONAME).write_bytes(b"")
    assert bash(check, tmp_path / "bin", LIB_DIRS=str(libs)).stdout.strip() == "present"


def test_missing_library_without_apt_get_is_a_clear_error(tmp_path):
    fake_tool(tmp_path / "bin", "ldconfig", "echo '0 libs found in cache'")
    res = bash("ensure_libusb || echo rc=$?", tmp_path / "bin", APT_GET="dinovo-no-such-apt-get")
    assert res.stdout.strip() == "rc=1"
    assert "libusb-1.0, which is missing" in res.stderr and "no apt-get here" in res.stderr


def test_missing_library_is_installed_and_said_so(tmp_path):
    """apt-get (fake, via a fake sudo when not root) runs once; afterwards the fake cache lists the library."""
    cache = tmp_path / "cache"
    cache.write_text("0 libs found in cache\n")
    fake_tool(tmp_path / "bin", "ldconfig", f'cat "{cache}"')
    fake_tool(tmp_path / "bin", "sudo", 'exec "$@"')
    fake_tool(tmp_path / "bin", "apt-get",
              f'echo "$@" >> "{tmp_path}/apt-calls"\n'
              f'case "$1" in install) printf "\\t{SONAME} (libc6,x86-64) => /lib/{SONAME}\\n" >> "{cache}";; esac')
    res = bash("ensure_libusb && echo ok", tmp_path / "bin")
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines()[0].startswith("[setup] open3d needs the system library libusb-1.0")
    assert "installing Debian package libusb-1.0-0" in res.stdout
    assert res.stdout.splitlines()[-2:] == ["[setup] installed libusb-1.0-0", "ok"]
    calls = (tmp_path / "apt-calls").read_text().splitlines()
    assert calls == ["update -qq", "install -y -qq libusb-1.0-0"]


@pytest.mark.skipif(not libusb_installed(), reason="libusb-1.0 is not installed on this machine")
@pytest.mark.parametrize("job, expected", [
    ("test", "-m pytest -q tests/test_x.py"),
    ("demo", "dinovo demo --frames 50"),
])
def test_jobs_still_dispatch_when_executed(tmp_path, job, expected):
    """The script executed (not sourced) in a copy of the repository whose .venv is fake: after the checks
    it installs with pip and then runs the job (pytest, or the demo), passing the remaining arguments on."""
    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    (repo / "scripts" / "setup.sh").write_text(SETUP.read_text())
    calls = tmp_path / "calls"
    fake_tool(repo / ".venv" / "bin", "python", f'echo "python $*" >> "{calls}"')
    fake_tool(repo / ".venv" / "bin", "dinovo", f'echo "dinovo $*" >> "{calls}"')
    fake_tool(tmp_path / "bin", "apt-get", f'echo "apt-get $*" >> "{calls}"')
    args = ["tests/test_x.py"] if job == "test" else ["--frames", "50"]
    res = subprocess.run(["bash", str(repo / "scripts" / "setup.sh"), job, *args], capture_output=True,
                         text=True, timeout=60, env=dict(os.environ, PYTHON=sys.executable,
                                                         PATH=f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}"))
    assert res.returncode == 0, res.stderr
    lines = calls.read_text().splitlines()
    assert not any(ln.startswith("apt-get") for ln in lines)
    assert lines[0].startswith("python -m pip install") and "-c constraints.txt -e .[test]" in lines[0]
    assert lines[-1].endswith(expected)
