"""Trivial baselines: the constant-velocity straight line (dinovo_slam.evaluation.constant_velocity_ate) and
the naive ORB two-frame odometry of benchmarks/naive_orb.py (smoke test on the shared KITTI 06 clip, skipped
when ../shared is absent)."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dinovo_slam.errors import TrajectoryError
from dinovo_slam.evaluation import constant_velocity_ate, evaluate
from dinovo_slam.trajectory import Trajectory, read_trajectory

ROOT = Path(__file__).resolve().parents[1]
KITTI = ROOT.parent / "shared" / "datasets" / "kitti_odometry_subset"
NAIVE_ORB = ROOT / "benchmarks" / "naive_orb.py"


def right_angle_turn(leg: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(times, positions): constant speed `leg` along x for 1 s, then `leg` along y for 1 s; n samples."""
    t = np.linspace(0.0, 2.0, n)
    p = np.stack([leg * np.minimum(t, 1.0), leg * np.maximum(t - 1.0, 0.0), np.zeros(n)], axis=1)
    return t, p


def poses_at(positions: np.ndarray) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(positions), 1, 1))
    poses[:, :3, 3] = positions
    return poses


def test_straight_constant_speed_ground_truth_scores_zero():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.05, 0.15, 40))  # uneven frame times, constant speed in time
    v, p0 = np.array([1.5, -0.3, 12.0]), np.array([4.0, 2.0, -7.0])
    gt = p0 + np.outer(t - t[0], v)
    assert constant_velocity_ate(gt, t) == pytest.approx(0.0, abs=1e-9)
    gt_k = p0 + np.outer(np.arange(40), v)  # without timestamps: by index
    assert constant_velocity_ate(gt_k) == pytest.approx(0.0, abs=1e-9)


def test_right_angle_turn_gives_the_known_value():
    """Two equal legs L at right angles, uniform in time: the best line leaves RMSE L / sqrt(24) (continuum)."""
    t, gt = right_angle_turn(10.0, 4001)
    ate = constant_velocity_ate(gt, t)
    assert ate == pytest.approx(10.0 / math.sqrt(24.0), rel=1e-3)  # 2.0412 m
    # Sim(3) invariance of the metric: a similar ground truth scales the ATE by its scale
    rot = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    assert constant_velocity_ate(3.0 * gt @ rot.T + 5.0, t) == pytest.approx(3.0 * ate, rel=1e-9)


def test_matches_the_sim3_evaluation_of_a_straight_line():
    """The closed form is what `evaluate` (evo's Umeyama, Sim(3)) gives for p_k = t_k v, whatever v.

    evo refuses exactly collinear points, so the line gets an off-axis wiggle of 1e-7 of its length."""
    t, gt = right_angle_turn(10.0, 201)
    for v in (np.array([0.0, 0.0, 1.0]), np.array([0.3, -2.0, 5.0])):
        line = np.outer(t, v)
        side = np.cross(v, [1.0, 0.0, 0.0]) if abs(v[0]) < 0.9 * np.linalg.norm(v) else np.cross(v, [0, 1.0, 0])
        wiggle = 1e-7 * np.linalg.norm(v) * 2.0 * np.sin(7.0 * t)[:, None] * side / np.linalg.norm(side)
        est = Trajectory(t, poses_at(line + wiggle))
        m = evaluate(est, Trajectory(t, poses_at(gt)))
        assert m.ate_rmse_m == pytest.approx(constant_velocity_ate(gt, t), rel=1e-5)


def test_bad_input_is_a_trajectory_error():
    with pytest.raises(TrajectoryError, match="at least 3"):
        constant_velocity_ate(np.zeros((2, 3)))
    with pytest.raises(TrajectoryError, match=r"shape \(N, 3\)"):
        constant_velocity_ate(np.zeros((5, 2)))
    with pytest.raises(TrajectoryError, match="timestamps for"):
        constant_velocity_ate(np.zeros((5, 3)), np.arange(4.0))
    with pytest.raises(TrajectoryError, match="equal"):
        constant_velocity_ate(np.random.default_rng(0).normal(size=(5, 3)), np.ones(5))


@pytest.mark.skipif(not KITTI.is_dir(), reason=f"shared KITTI subset not found at {KITTI}")
def test_naive_orb_smoke_on_kitti_clip(tmp_path):
    """The script as users run it, on the first 15 frames: trajectory, JSON, ATE and fps."""
    frames = 15
    traj, out = tmp_path / "traj_tum.txt", tmp_path / "naive_orb.json"
    res = subprocess.run([sys.executable, str(NAIVE_ORB), str(KITTI), "--end", str(frames), "--traj", str(traj),
                          "--json", str(out)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    report = json.loads(out.read_text())
    assert f"wrote {out}" in res.stdout and json.loads(res.stdout[:res.stdout.rindex("}") + 1]) == report
    assert report["frames"] == frames and report["fps"] > 0 and report["pairs_without_pose"] == 0
    est = read_trajectory(traj)
    assert len(est) == frames
    # a car driving ~1.2 m a frame almost straight: odometry with unit steps scaled by Sim(3) gets the shape
    assert 0.0 <= report["ate_rmse_m"] < 0.1 * report["path_length_m"]
    assert 0.5 < report["scale"] < 2.0
    assert report["constant_velocity_ate_rmse_m"] == pytest.approx(constant_velocity_ate(
        np.loadtxt(KITTI / "poses" / "06.txt")[:frames].reshape(-1, 3, 4)[:, :, 3],
        np.loadtxt(KITTI / "sequences" / "06" / "times.txt")[:frames]), rel=1e-9)
