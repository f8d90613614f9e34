"""Robustness, each case with its outcome asserted: bad frames, tracking loss and re-initialisation, NaN at
the boundary, Ctrl-C and crashes leaving their results, runs never overwriting each other.

Synthetic data: the 150-frame drive (640x192), rendered once per session and shared with test_export.py;
a sequence copy links its images, so single frames can be replaced.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from dinovo_slam import run_folder
from dinovo_slam.config import load_config
from dinovo_slam.evaluation import constant_velocity_ate, evaluate
from dinovo_slam.pipeline import Pipeline
from dinovo_slam.trajectory import Trajectory, read_trajectory

DRIVE_FRAMES = 150
DINOVO = Path(sys.executable).parent / "dinovo"


@pytest.fixture(scope="module")
def drive(drive150) -> Path:
    return drive150


def copy_sequence(seq: Path, dst: Path, frames: int | None = None) -> Path:
    """A KITTI-layout copy (first `frames` frames) whose images are symlinks."""
    new = dst / "sequences" / "00"
    (new / "image_2").mkdir(parents=True)
    (new / "calib.txt").write_bytes((seq / "calib.txt").read_bytes())
    times = (seq / "times.txt").read_text().splitlines()[:frames]
    (new / "times.txt").write_text("\n".join(times) + "\n")
    (dst / "poses").mkdir()
    poses = (seq.parents[1] / "poses" / "00.txt").read_text().splitlines()[:frames]
    (dst / "poses" / "00.txt").write_text("\n".join(poses) + "\n")
    for img in sorted((seq / "image_2").iterdir())[:frames]:
        os.symlink(img, new / "image_2" / img.name)
    return new


def replace_frame(seq: Path, k: int, image: np.ndarray | bytes) -> None:
    target = seq / "image_2" / f"{k:06d}.png"
    target.unlink()
    if isinstance(image, bytes):
        target.write_bytes(image)
    else:
        assert cv2.imwrite(str(target), image)


def run(data: Path, out: Path, *overrides: str):
    cfg = load_config("default", ["output.save_plot=false", *overrides])
    return Pipeline(cfg, data, out, show_progress=False).run()


def gt_trajectory(seq: Path, n: int) -> Trajectory:
    times = np.loadtxt(seq / "times.txt")[:n]
    rows = np.loadtxt(seq.parents[1] / "poses" / "00.txt")[:n]
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return Trajectory(times, poses)


def constant_velocity_baseline(traj: Trajectory, gt: Trajectory) -> float:
    """ATE of the constant-velocity line on the ground truth of the frames `traj` holds."""
    idx = np.abs(gt.timestamps[:, None] - traj.timestamps[None, :]).argmin(axis=0)
    assert np.abs(gt.timestamps[idx] - traj.timestamps).max() < 1e-3
    return constant_velocity_ate(gt.positions[idx], gt.timestamps[idx])


def segment(traj: Trajectory, a: int, b: int) -> Trajectory:
    return Trajectory(traj.timestamps[a:b], traj.poses[a:b])


# --- bad frames ----------------------------------------------------------------------------------------------
def test_corrupt_and_missing_frames_are_skipped_with_a_warning_naming_them(drive, tmp_path):
    seq = copy_sequence(drive, tmp_path / "seq", frames=45)
    replace_frame(seq, 25, b"\x89PNG\r\n\x1a\n truncated")
    (seq / "image_2" / "000035.png").unlink()  # listed in times.txt, absent on disk
    result = run(seq, tmp_path / "out")
    m = result.metrics
    assert m["status"] == "ok" and m["initialized"]
    assert m["skipped_frames"] == [25, 35]
    assert m["frames"] == 43
    log_text = (result.run_dir / "log.txt").read_text()
    assert "skipping frame 25" in log_text and "000025.png" in log_text
    assert "skipping frame 35" in log_text and "000035.png" in log_text
    traj = read_trajectory(result.run_dir / "trajectory_tum.txt")
    assert len(traj) == 43
    cv = constant_velocity_baseline(traj, gt_trajectory(seq, 45))  # ~8.5 % of the path
    assert m["ate_rmse_m"] <= min(0.02 * m["path_length_m"], 0.5 * cv), (m["ate_rmse_m"], m["path_length_m"], cv)


# --- too little texture or motion ----------------------------------------------------------------------------
def test_textureless_sequence_does_not_crash_and_reports_no_initialisation(tmp_path):
    seq = tmp_path / "flat" / "sequences" / "00"
    (seq / "image_0").mkdir(parents=True)
    for k in range(12):
        assert cv2.imwrite(str(seq / "image_0" / f"{k:06d}.png"), np.full((96, 160), 128, np.uint8))
    (seq / "calib.txt").write_text("P0: 100 0 80 0 0 100 48 0 0 0 1 0\n")
    (seq / "times.txt").write_text("".join(f"{0.1 * k}\n" for k in range(12)))
    result = run(seq, tmp_path / "out")
    m = result.metrics
    assert m["status"] == "ok" and m["frames"] == 12 and m["initialized"] is False
    traj = read_trajectory(result.run_dir / "trajectory_tum.txt")
    assert len(traj) == 12 and np.ptp(traj.positions, axis=0).max() == 0.0  # no motion invented
    assert "could not initialise" in (result.run_dir / "log.txt").read_text()


def test_static_camera_does_not_invent_motion(drive, tmp_path):
    seq = copy_sequence(drive, tmp_path / "seq", frames=15)
    first = cv2.imread(str(seq / "image_2" / "000000.png"))
    for k in range(1, 15):
        replace_frame(seq, k, first)
    result = run(seq, tmp_path / "out")
    m = result.metrics
    assert m["status"] == "ok" and m["initialized"] is False
    assert np.ptp(read_trajectory(result.run_dir / "trajectory_tum.txt").positions, axis=0).max() == 0.0


LOSS_FRAMES, LOST = 90, range(40, 46)


@pytest.fixture(scope="module")
def tracking_loss(drive, tmp_path_factory):
    """Frames 40-42 blanked and 43-45 pure noise: (run result, trajectory, ground truth)."""
    base = tmp_path_factory.mktemp("tracking_loss")
    seq = copy_sequence(drive, base / "seq", frames=LOSS_FRAMES)
    shape = cv2.imread(str(seq / "image_2" / "000000.png")).shape
    rng = np.random.default_rng(1)
    for k in LOST:
        replace_frame(seq, k, np.zeros(shape, np.uint8) if k < 43 else rng.integers(0, 256, shape, dtype=np.uint8))
    result = run(seq, base / "out")
    return result, read_trajectory(result.run_dir / "trajectory_tum.txt"), gt_trajectory(seq, LOSS_FRAMES)


def test_tracking_loss_is_reported_and_the_system_reinitialises(tracking_loss):
    """Tracking is lost, reported, and a new map starts (initialised at frame 54 from 47..54); the map
    before the loss is tracked well, the new map keeps its scale. Bounds: half the constant-velocity line's
    ATE on the same frames (measured: frames 0-40 0.018 m vs 2.215 m; whole run 1.28 m vs 8.60 m)."""
    result, traj, gt = tracking_loss
    m = result.metrics
    n = LOSS_FRAMES
    assert m["status"] == "ok" and m["frames"] == n and m["initialized"]
    tl = m["tracking_lost"]
    assert tl["count"] >= 3 and set(tl["frames"]) <= set(LOST) and tl["frames"][:3] == [40, 41, 42]
    assert tl["reinitialisations"] == 1
    assert "re-initialising" in (result.run_dir / "log.txt").read_text()
    assert len(traj) == n and np.isfinite(traj.poses).all()
    # the map before the loss on its own
    a, b = 0, 40
    seg = evaluate(segment(traj, a, b), segment(gt, a, b))
    cv = constant_velocity_ate(gt.positions[a:b], gt.timestamps[a:b])
    assert seg.ate_rmse_m <= 0.5 * cv, (a, b, seg.ate_rmse_m, cv)
    # the new map continues the old one's scale (taken from the motion before the loss)
    s1 = seg.scale
    s2 = evaluate(segment(traj, 60, n), segment(gt, 60, n)).scale
    assert 0.7 < s2 / s1 < 1.4, (s1, s2)
    # the whole run (the lost frames themselves are extrapolated)
    cv = constant_velocity_ate(gt.positions, gt.timestamps)
    assert m["ate_rmse_m"] <= 0.5 * cv, (m["ate_rmse_m"], m["path_length_m"], cv)


def test_the_reinitialised_map_beats_half_the_constant_velocity_line(tracking_loss):
    """The map started after the loss, on its own (its two-view scale comes from the extrapolated motion).
    Measured: ATE 0.063 m on frames 60-90 against the constant-velocity line's 0.161 m (0.39 of it). It
    failed (0.187 m, an expected failure) until the Lucas-Kanade window went from 21 to 11 px."""
    _, traj, gt = tracking_loss
    a, b = 60, LOSS_FRAMES
    seg = evaluate(segment(traj, a, b), segment(gt, a, b))
    cv = constant_velocity_ate(gt.positions[a:b], gt.timestamps[a:b])
    assert seg.ate_rmse_m <= 0.5 * cv, (
        f"frames {a}-{b}: ATE {seg.ate_rmse_m:.3f} m; constant-velocity line {cv:.3f} m (bound: half of it)")


# --- NaN / inf at the boundary -------------------------------------------------------------------------------
def test_nan_from_the_frontend_is_caught_naming_the_frame(drive, tmp_path, monkeypatch):
    from dinovo_slam.frontend.classical import ClassicalFrontend

    real = ClassicalFrontend.track

    def poisoned(self, frame):
        batch = real(self, frame)
        if frame.index == 17:
            f = self.graph.keyframes[-1]
            self.graph.pose_cw[f] = self.graph.pose_cw[f] * np.nan
        return batch

    monkeypatch.setattr(ClassicalFrontend, "track", poisoned)
    with pytest.raises(RuntimeError, match=r"EstimateError: frame 17: the frontend's pose of keyframe"):
        run(drive, tmp_path / "out", "data.end=30")
    run_dir = run_folder_of(tmp_path / "out")
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["status"] == "failed" and "frame 17" in m["error"]
    assert "frame 17" in (run_dir / "log.txt").read_text()


def test_inf_from_the_backend_is_caught_naming_the_frame(drive, tmp_path, monkeypatch):
    from dinovo_slam.backend import IsamBackend

    real = IsamBackend.poses_wc

    def poisoned(self, frames):
        out = real(self, frames)
        if out:
            f = max(out)
            out[f] = out[f].copy()
            out[f][0, 3] = np.inf
        return out

    monkeypatch.setattr(IsamBackend, "poses_wc", poisoned)  # patched in this process: the map runs inline
    with pytest.raises(RuntimeError, match=r"EstimateError: frame \d+: the backend's pose of keyframe \d+"):
        run(drive, tmp_path / "out", "data.end=40", "backend.process=false")


def run_folder_of(out: Path) -> Path:
    return (out / "latest").resolve()


# --- interrupt and crash -------------------------------------------------------------------------------------
def dinovo_cmd(*args) -> list[str]:
    exe = [str(DINOVO)] if DINOVO.exists() else [sys.executable, "-m", "dinovo_slam.cli"]
    return [*exe, *map(str, args)]


def _default_sigint() -> None:
    # a test run in the background of a non-interactive shell inherits SIGINT ignored (POSIX), and Python
    # then never raises KeyboardInterrupt: give the child the disposition a terminal user's process has
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_sigint_mid_run_leaves_trajectory_config_and_log_and_exits_130(drive, tmp_path, sig):
    out = tmp_path / "out"
    proc = subprocess.Popen(dinovo_cmd("run", drive, "--out", out, "--set", "output.save_plot=false"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, MPLBACKEND="Agg"), preexec_fn=_default_sigint)
    try:
        deadline = time.monotonic() + 120
        log_file = None
        while time.monotonic() < deadline:  # wait until the frontend has initialised: a trajectory exists
            runs = [p for p in out.glob("2*") if (p / "log.txt").is_file()] if out.is_dir() else []
            if runs and "initialised at frame" in (runs[0] / "log.txt").read_text():
                log_file = runs[0] / "log.txt"
                break
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.2)
        assert log_file is not None, "the run never initialised"
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    run_dir = log_file.parent
    for name in ("config.yaml", "log.txt", "metrics.json", "trajectory_tum.txt", "trajectory_kitti.txt"):
        assert (run_dir / name).is_file(), name
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["status"] == "interrupted"
    n = len(read_trajectory(run_dir / "trajectory_tum.txt"))
    assert 8 <= n == m["frames"] < DRIVE_FRAMES  # the frames processed so far, not the whole sequence
    assert "interrupted" in (run_dir / "log.txt").read_text()
    assert load_config(run_dir / "config.yaml").output.save_plot is False


CRASHING_CLI = """
import sys
from dinovo_slam.cli import main
from dinovo_slam.frontend.classical import ClassicalFrontend
real = ClassicalFrontend.track
def track(self, frame):
    if frame.index == 25:
        raise MemoryError("simulated crash in the frontend at frame 25")
    return real(self, frame)
ClassicalFrontend.track = track
sys.argv = ["dinovo", *sys.argv[1:]]
main()
"""


def test_crash_mid_run_leaves_results_and_exits_nonzero(drive, tmp_path):
    """An unexpected exception inside the frontend (injected into the real CLI process) at frame 25."""
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-c", CRASHING_CLI, "run", str(drive), "--out", str(out), "--set",
                           "output.save_plot=false", "--set", "data.end=40"],
                          capture_output=True, text=True, timeout=300, env=dict(os.environ, MPLBACKEND="Agg"))
    assert proc.returncode not in (0, 130), proc.stderr
    assert "simulated crash" in proc.stderr
    run_dir = run_folder_of(out)
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["status"] == "failed" and "simulated crash" in m["error"]
    assert len(read_trajectory(run_dir / "trajectory_tum.txt")) == 25  # frames 0-24
    assert (run_dir / "config.yaml").is_file()
    assert "run failed" in (run_dir / "log.txt").read_text()


# --- run folders ---------------------------------------------------------------------------------------------
def test_two_runs_in_the_same_second_never_overwrite_each_other(drive, tmp_path, monkeypatch):
    monkeypatch.setattr(run_folder.time, "strftime", lambda fmt: "20250101-000000")
    first = run(drive, tmp_path, "data.end=12")
    stamp = (first.run_dir / "metrics.json").read_bytes()
    second = run(drive, tmp_path, "data.end=10")
    assert first.run_dir != second.run_dir
    assert [first.run_dir.name, second.run_dir.name] == ["20250101-000000", "20250101-000000-1"]
    assert (first.run_dir / "metrics.json").read_bytes() == stamp  # the first run is untouched
    assert json.loads((second.run_dir / "metrics.json").read_text())["frames"] == 10
    assert (tmp_path / "latest").resolve() == second.run_dir.resolve()
