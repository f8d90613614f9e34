"""The `dinovo` command line, run as users run it (the console script, in a subprocess, for exit codes).

Data are tiny files written to tmp_path: a 10-frame KITTI-layout sequence (random texture shifted a few
pixels per frame) and TUM trajectories with a known similarity and noise.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from dinovo_slam.config import load_config
from dinovo_slam.data.poses import quat_to_matrix
from dinovo_slam.evaluation import evaluate
from dinovo_slam.trajectory import Trajectory, read_trajectory, write_tum

DINOVO = Path(sys.executable).parent / "dinovo"
W, H, N_FRAMES, SHIFT_PX = 128, 96, 10, 3
WORLDS = ("driving_loop", "indoor_sweep", "aliasing")


def dinovo(*args: str | Path, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ, MPLBACKEND="Agg", COLUMNS="80")
    exe = [str(DINOVO)] if DINOVO.exists() else [sys.executable, "-m", "dinovo_slam.cli"]
    return subprocess.run([*exe, *map(str, args)], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


def write_tiny_kitti(root: Path) -> Path:
    """sequences/00 with 10 grey 128x96 frames of blurred noise moving SHIFT_PX to the left per frame."""
    seq = root / "sequences" / "00"
    (seq / "image_0").mkdir(parents=True)
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur((rng.random((H + 40, W + 60)) * 255).astype(np.uint8), (5, 5), 1.5)
    for i in range(N_FRAMES):
        x = 10 + SHIFT_PX * i
        assert cv2.imwrite(str(seq / "image_0" / f"{i:06d}.png"), texture[20:20 + H, x:x + W])
    (seq / "calib.txt").write_text("P0: 100 0 64 0 0 100 48 0 0 0 1 0\n")
    (seq / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(N_FRAMES)))
    return root


@pytest.fixture(scope="module")
def tiny_kitti(tmp_path_factory) -> Path:
    return write_tiny_kitti(tmp_path_factory.mktemp("tiny_kitti"))


def files_of(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def assert_one_clear_line(stderr: str, *needles: str) -> None:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith("error: "), stderr
    assert "Traceback" not in stderr
    for n in needles:
        assert n in lines[0], stderr


# --- help and argument errors ----------------------------------------------------------------------------

def test_help_lists_the_commands(tmp_path: Path) -> None:
    res = dinovo("--help", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    for command in ("run", "eval", "synth", "demo"):
        assert re.search(rf"\b{command}\b", res.stdout), res.stdout


def test_no_arguments_shows_usage(tmp_path: Path) -> None:
    res = dinovo(cwd=tmp_path)
    assert "Usage" in res.stdout + res.stderr
    assert "Traceback" not in res.stdout + res.stderr


@pytest.mark.parametrize("args, needle", [
    (["run"], "Missing argument"),
    (["run", "x", "--bogus"], "No such option: --bogus"),
    (["synth", "driving_loop", "seq", "--frames", "1"], "--frames"),
    (["nosuchcommand"], "nosuchcommand"),
])
def test_usage_errors_exit_2_without_traceback(tmp_path: Path, args: list[str], needle: str) -> None:
    res = dinovo(*args, cwd=tmp_path)
    assert res.returncode == 2
    assert "Traceback" not in res.stdout + res.stderr
    assert "Usage: dinovo" in res.stderr and needle in res.stderr, res.stderr
    assert not (tmp_path / "seq").exists()


@pytest.mark.parametrize("override, needle", [
    ("frontend.nosuch=1", "unknown config key 'frontend.nosuch'"),
    ("nosuchsection.key=1", "unknown config key 'nosuchsection.key'"),
    ("frontend.patches_per_frame=0", "config key 'frontend.patches_per_frame'"),
    ("data.stride=0", "config key 'data.stride'"),
    ("patches_per_frame=96", "patches_per_frame"),
])
def test_run_bad_override_exits_2_with_one_line(tiny_kitti: Path, tmp_path: Path, override: str, needle: str) -> None:
    out = tmp_path / "out"
    res = dinovo("run", tiny_kitti, "--set", override, "--out", out, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert_one_clear_line(res.stderr, needle)
    assert not out.exists()  # failed before a run folder was made


def test_run_unknown_preset_lists_the_presets(tiny_kitti: Path, tmp_path: Path) -> None:
    res = dinovo("run", tiny_kitti, "--config", "kitty", "--out", tmp_path / "out", cwd=tmp_path)
    assert res.returncode == 2
    assert_one_clear_line(res.stderr, "kitty", "kitti_loop", "default")


def test_run_missing_weights_fails_before_processing(tiny_kitti: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    res = dinovo("run", tiny_kitti, "--set", "frontend.kind=dinovo", "--set", "frontend.learned.weights=none",
                 "--out", out, cwd=tmp_path)
    assert res.returncode != 0
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    err = res.stderr
    assert "weights" in err
    assert "--weights" in err and "frontend.learned.weights" in err and "frontend.kind=classical" in err
    # no frame was processed: no trajectory, no metrics
    for name in ("trajectory_tum.txt", "trajectory_kitti.txt", "metrics.json"):
        assert not list(out.rglob(name)), name


def test_run_missing_path_exits_2_naming_it(tmp_path: Path) -> None:
    missing = tmp_path / "no_such_sequence"
    out = tmp_path / "out"
    res = dinovo("run", missing, "--out", out, cwd=tmp_path)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    assert res.stderr.startswith("error: ")
    assert str(missing) in res.stderr
    assert not out.exists()


def test_synth_unknown_world_exits_2_listing_worlds(tmp_path: Path) -> None:
    res = dinovo("synth", "nosuchworld", tmp_path / "seq", cwd=tmp_path)
    assert res.returncode == 2
    assert_one_clear_line(res.stderr, "nosuchworld", *WORLDS)
    assert not (tmp_path / "seq").exists()


# --- eval ------------------------------------------------------------------------------------------------

def _yaw(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


SCALE, NOISE = 2.5, 0.02


@pytest.fixture(scope="module")
def tum_pair(tmp_path_factory) -> tuple[Path, Path]:
    """GT: a 3-D curve (60 poses, heading along the path). EST: s R GT + t, plus N(0, NOISE) on positions."""
    folder = tmp_path_factory.mktemp("tum_pair")
    n = 60
    t = np.linspace(0.0, 6.0, n)
    a = np.linspace(0.0, 1.5 * np.pi, n)
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, :3, 3] = np.stack([5 * np.cos(a), 3 * np.sin(a), 0.5 * np.sin(3 * a)], axis=1)
    gt[:, :3, :3] = [_yaw(ai + np.pi / 2) for ai in a]
    R = quat_to_matrix(0.1, -0.2, 0.3, 0.9)  # x y z w, normalised inside
    tr = np.array([1.0, -2.0, 0.5])
    est = gt.copy()
    est[:, :3, :3] = R @ gt[:, :3, :3]
    rng = np.random.default_rng(7)
    est[:, :3, 3] = SCALE * gt[:, :3, 3] @ R.T + tr + rng.normal(0.0, NOISE, (n, 3))
    gt_path, est_path = folder / "gt.txt", folder / "est.txt"
    write_tum(gt_path, Trajectory(t, gt))
    write_tum(est_path, Trajectory(t, est))
    return est_path, gt_path


def test_eval_prints_ate_matching_evaluate(tum_pair: tuple[Path, Path], tmp_path: Path) -> None:
    est_path, gt_path = tum_pair
    res = dinovo("eval", est_path, gt_path, "--out", tmp_path / "eval", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    first = res.stdout.splitlines()[0]
    assert first.startswith("ATE RMSE: "), res.stdout
    m = re.fullmatch(r"ATE RMSE: ([0-9.]+) m", first)
    assert m, first
    printed = float(m.group(1))
    expected = evaluate(read_trajectory(est_path), read_trajectory(gt_path)).ate_rmse_m
    assert printed == pytest.approx(expected, abs=1e-6)
    # known answer: the noise seen in ground-truth units (divided by the scale), 3 axes
    assert expected == pytest.approx(NOISE * np.sqrt(3) / SCALE, rel=0.25)


def test_eval_json(tum_pair: tuple[Path, Path], tmp_path: Path) -> None:
    est_path, gt_path = tum_pair
    res = dinovo("eval", est_path, gt_path, "--json", "--out", tmp_path / "eval", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout)
    m = evaluate(read_trajectory(est_path), read_trajectory(gt_path))
    assert report["ate_rmse_m"] == pytest.approx(m.ate_rmse_m, rel=1e-9)
    assert report["scale"] == pytest.approx(1.0 / SCALE, rel=0.02)
    assert json.loads((tmp_path / "eval" / "est_eval.json").read_text())["ate_rmse_m"] == report["ate_rmse_m"]


def test_eval_missing_file_fails_cleanly(tum_pair: tuple[Path, Path], tmp_path: Path) -> None:
    _, gt_path = tum_pair
    res = dinovo("eval", tmp_path / "nope.txt", gt_path, cwd=tmp_path)
    assert res.returncode != 0
    assert "Traceback" not in res.stderr
    assert "nope.txt" in res.stderr


# --- end to end ------------------------------------------------------------------------------------------

def _check_run_folder(run: Path, times: np.ndarray, overrides: list[str]) -> None:
    for name in ("config.yaml", "metrics.json", "trajectory_tum.txt", "trajectory_kitti.txt", "log.txt"):
        assert (run / name).is_file(), f"{name} missing in {run}: {sorted(p.name for p in run.iterdir())}"
    assert load_config(run / "config.yaml") == load_config(None, overrides)
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["frames"] == N_FRAMES
    assert metrics["status"] == "ok"
    assert metrics["wall_s"] > 0 and metrics["fps"] > 0 and metrics["peak_rss_mb"] > 0
    assert metrics["fps"] == pytest.approx(N_FRAMES / metrics["wall_s"], rel=1e-6)
    tum = [ln.split() for ln in (run / "trajectory_tum.txt").read_text().splitlines()
           if ln.strip() and not ln.startswith("#")]
    assert len(tum) == N_FRAMES and all(len(r) == 8 for r in tum)
    np.testing.assert_allclose([float(r[0]) for r in tum], times, atol=1e-9)
    kitti = [ln.split() for ln in (run / "trajectory_kitti.txt").read_text().splitlines() if ln.strip()]
    assert len(kitti) == N_FRAMES and all(len(r) == 12 for r in kitti)
    traj = read_trajectory(run / "trajectory_tum.txt")
    np.testing.assert_allclose(traj.poses[:, :3, :],
                               np.array([[float(x) for x in r] for r in kitti]).reshape(-1, 3, 4), atol=1e-9)
    assert (run / "log.txt").stat().st_size > 0


def test_run_end_to_end_twice(tiny_kitti: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    overrides = ["runtime.seed=3", "runtime.device=cpu"]
    args = ["run", tiny_kitti, "--out", out, *[x for o in overrides for x in ("--set", o)]]
    times = np.loadtxt(tiny_kitti / "sequences" / "00" / "times.txt")

    first_res = dinovo(*args, cwd=tmp_path)
    assert first_res.returncode == 0, first_res.stderr
    runs = sorted(p for p in out.iterdir() if p.name != "latest")
    assert len(runs) == 1
    first = runs[0]
    assert re.fullmatch(r"\d{8}-\d{6}(-\d+)?", first.name)
    assert (out / "latest").resolve() == first.resolve()
    assert str(first) in first_res.stdout and f"frames: {N_FRAMES}" in first_res.stdout
    _check_run_folder(first, times, overrides)
    snapshot = files_of(first)

    second_res = dinovo(*args, cwd=tmp_path)
    assert second_res.returncode == 0, second_res.stderr
    runs = sorted(p for p in out.iterdir() if p.name != "latest")
    assert len(runs) == 2
    second = next(r for r in runs if r != first)
    assert (out / "latest").resolve() == second.resolve()
    _check_run_folder(second, times, overrides)
    assert files_of(first) == snapshot  # the first run is untouched
    # same seed, same input, CPU: the same trajectory
    assert (second / "trajectory_kitti.txt").read_bytes() == snapshot["trajectory_kitti.txt"]
    assert not (tmp_path / "runs").exists()  # --out was honoured
