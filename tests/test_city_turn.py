"""The default pipeline through a 90-degree city turn (the `city` world, session fixture `city_turn160`:
seed 5, 160 frames at 640x192, ~134 m, one left turn at frames 33-72, moving cars and exposure changes).

Every bound names the trivial baseline it beats and sits at most half of that baseline's error:
- ATE: the constant-velocity straight line (`constant_velocity_ate`, Sim(3) aligned like the estimate).
- scale drift (estimated / true path length over 50-frame windows, one Sim(3) alignment of the whole run):
  the same aligned constant-velocity line, whose windows are off by its fixed step against the true speed
  and by cutting the corner (measured: up to 18 % here).
- heading through the turn: the constant-velocity line has one orientation (zero rotation), so its error is
  the whole turn (~90 degrees).
Measured on this clip (classical frontend, CPU): ATE 0.19 m vs 11.09 m for the line; window step ratios
0.993-1.011 vs the line's 0.818-0.842; turn rotation error 0.41 degrees of 90.0. Render + run: ~33 s (2 CPUs).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dinovo_slam.config import load_config
from dinovo_slam.evaluation import constant_velocity_ate, constant_velocity_line, evaluate
from dinovo_slam.pipeline import Pipeline
from dinovo_slam.trajectory import Trajectory, read_kitti, read_trajectory

DRIFT_WINDOW = 50  # frames (~45 m at the city's ~9 m/s)
MAX_STEP_RATIO_DEV = 0.15  # estimated / true path length over a window, after one Sim(3) alignment
TURN_MARGIN = 5  # frames before and after the layout's turn: straight driving on both sides
MAX_TURN_ERR_DEG = 3.0


def ground_truth(seq: Path) -> Trajectory:
    return read_kitti(seq.parents[1] / "poses" / "00.txt", seq / "times.txt")


def window_step_ratios(positions: np.ndarray, gt_positions: np.ndarray, window: int) -> np.ndarray:
    """Path length of `positions` over each `window`-frame window divided by the ground truth's."""
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    gt_steps = np.linalg.norm(np.diff(gt_positions, axis=0), axis=1)
    c, cg = np.r_[0.0, np.cumsum(steps)], np.r_[0.0, np.cumsum(gt_steps)]
    return (c[window:] - c[:-window]) / (cg[window:] - cg[:-window])


def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


@pytest.fixture(scope="module")
def city_run(city_turn160, tmp_path_factory):
    cfg = load_config("default", ["output.save_plot=false", "output.save_map=false"])
    result = Pipeline(cfg, city_turn160, tmp_path_factory.mktemp("city_turn"), show_progress=False).run()
    est = read_trajectory(result.run_dir / "trajectory_tum.txt")
    gt = ground_truth(city_turn160)
    return result, est, gt


def test_the_clip_contains_a_full_turn_after_initialisation(city_turn160, city_run):
    result, _, gt = city_run
    turns = json.loads((city_turn160.parents[1] / "world.json").read_text())["layout"]["turns"]
    big = [t for t in turns if abs(t["angle_deg"]) >= 90.0]
    assert big, turns
    k0, k1 = big[0]["frames"]
    assert 20 <= k0 - TURN_MARGIN and k1 + TURN_MARGIN < len(gt)  # inside the clip, after initialisation
    turn = rotation_deg(gt.poses[k0 - TURN_MARGIN, :3, :3].T @ gt.poses[k1 + TURN_MARGIN, :3, :3])
    assert turn >= 89.0, turn  # the poses turn as the layout says (vibration adds a little either way)
    assert result.metrics["initialized"] and result.metrics["frames"] == len(gt)


def test_city_turn_ate_beats_half_the_constant_velocity_line(city_run):
    result, est, gt = city_run
    m = result.metrics
    assert m["status"] == "ok" and m["tracking_lost"]["count"] == 0
    assert len(est) == len(gt)
    cv = constant_velocity_ate(gt.positions, gt.timestamps)
    ate = evaluate(est, gt).ate_rmse_m
    assert ate == pytest.approx(m["ate_rmse_m"], rel=1e-6)
    assert ate <= 0.5 * cv, f"ATE {ate:.3f} m; constant-velocity line {cv:.3f} m (bound: half of it)"


def test_city_turn_scale_drift_over_50_frame_windows(city_run):
    _, est, gt = city_run
    aligned = evaluate(est, gt).aligned_estimate.positions  # one Sim(3) for the whole run
    ours = window_step_ratios(aligned, gt.positions, DRIFT_WINDOW)
    line = window_step_ratios(constant_velocity_line(gt.positions, gt.timestamps), gt.positions, DRIFT_WINDOW)
    ours_dev, line_dev = np.abs(ours - 1.0).max(), np.abs(line - 1.0).max()
    bound = min(MAX_STEP_RATIO_DEV, 0.5 * line_dev)
    assert ours_dev <= bound, (f"step ratio {ours.min():.3f}..{ours.max():.3f} over {DRIFT_WINDOW}-frame windows; "
                               f"constant-velocity line {line.min():.3f}..{line.max():.3f}; bound +-{bound:.3f}")


def test_city_turn_heading_change_is_recovered(city_turn160, city_run):
    _, est, gt = city_run
    turns = json.loads((city_turn160.parents[1] / "world.json").read_text())["layout"]["turns"]
    k0, k1 = next(t["frames"] for t in turns if abs(t["angle_deg"]) >= 90.0)
    a, b = k0 - TURN_MARGIN, k1 + TURN_MARGIN
    R_gt = gt.poses[a, :3, :3].T @ gt.poses[b, :3, :3]
    R_est = est.poses[a, :3, :3].T @ est.poses[b, :3, :3]
    err = rotation_deg(R_gt.T @ R_est)
    # the constant-velocity line keeps one orientation: its error is the whole turn, rotation_deg(R_gt)
    assert err <= min(MAX_TURN_ERR_DEG, 0.5 * rotation_deg(R_gt)), (
        f"turn {a}-{b}: estimated {rotation_deg(R_est):.2f} deg, true {rotation_deg(R_gt):.2f} deg, error {err:.2f}")
