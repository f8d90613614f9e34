"""The onset of a turn at KITTI's resolution (session fixture `city_turn_onset`: city seed 202, route
frames 125-184, 1241x376, ~52 m; straight, then a turn of ~3 degrees per frame from frame ~20, 84 degrees by the end).

Here the window bundle adjustment alone, started at the motion model, slid the newest pose sideways at the
start of the turn (its translation 91 degrees off with 0.17 px tracks) and the scale ran away behind it.
The classical frontend now starts each new keyframe's pose from PnP RANSAC on its tracks of settled
patches (`PNP_PRESOLVE`). Bounds name their baselines and sit at most at half of them:
- ATE: the constant-velocity straight line (4.50 m here) and the same run without the PnP step (measured
  3.86 m, 7.4 % of the path); the bound is 1 % of the path (0.52 m, issue "Real driving"), below half of both.
  Measured with it: 0.042 m.
- the newest keyframe's translation direction, as the frontend first estimates it: without the PnP step up
  to 91 degrees off in the turn; the bound is 15 degrees (measured with it: at most ~6).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import dinovo_slam.frontend.classical as classical
from dinovo_slam.config import load_config
from dinovo_slam.data import open_sequence
from dinovo_slam.evaluation import constant_velocity_ate, evaluate
from dinovo_slam.frontend import build_frontend
from dinovo_slam.frontend.geometry_np import inv_pose
from dinovo_slam.pipeline import Pipeline
from dinovo_slam.trajectory import read_kitti, read_trajectory

MAX_ATE_PERCENT = 1.0
MAX_NEWEST_DIRECTION_DEG = 15.0


def test_the_clip_turns_after_a_straight_start(city_turn_onset):
    gt = read_kitti(city_turn_onset.parents[1] / "poses" / "00.txt", city_turn_onset / "times.txt")
    yaw = np.degrees(np.unwrap(np.arctan2(gt.poses[:, 0, 2], gt.poses[:, 2, 2])))
    assert abs(yaw[15] - yaw[0]) < 5.0 and abs(yaw[-1] - yaw[20]) > 80.0, (yaw[0], yaw[15], yaw[20], yaw[-1])


def test_turn_onset_ate_within_one_percent_of_the_path(city_turn_onset, tmp_path):
    cfg = load_config("default", ["output.save_plot=false", "output.save_map=false"])
    result = Pipeline(cfg, city_turn_onset, tmp_path, show_progress=False).run()
    gt = read_kitti(city_turn_onset.parents[1] / "poses" / "00.txt", city_turn_onset / "times.txt")
    m = evaluate(read_trajectory(result.run_dir / "trajectory_tum.txt"), gt)
    cv = constant_velocity_ate(gt.positions, gt.timestamps)
    bound = MAX_ATE_PERCENT / 100.0 * m.path_length_m
    assert bound <= 0.5 * cv
    assert result.metrics["tracking_lost"]["count"] == 0
    assert m.ate_rmse_m <= bound, (f"ATE {m.ate_rmse_m:.3f} m ({m.ate_percent_of_path:.2f} % of "
                                   f"{m.path_length_m:.1f} m); constant-velocity line {cv:.3f} m")


def _direction_errors(seq: Path) -> list[float]:
    """Angle (deg) between the estimated and true translation from the previous keyframe to the newest,
    taken right after each frame is tracked (the newest pose before later frames refine it)."""
    cfg = load_config("default", [])
    s = open_sequence(seq, cfg.data)
    fe = build_frontend(cfg.frontend, s.intrinsics, "cpu", 0)
    gt, errs = {}, []
    for fr in s.frames(lambda i, e: None):
        gt[fr.index] = fr.pose_wc
        fe.track(fr)
        kf = fe.graph.keyframes
        if not fe.initialized or len(kf) < 3 or kf[-1] != fr.index:
            continue
        a, b = kf[-2], kf[-1]
        t_est = (fe.graph.pose_cw[b] @ inv_pose(fe.graph.pose_cw[a]))[:3, 3]
        t_gt = (inv_pose(gt[b]) @ gt[a])[:3, 3]
        cos = t_est @ t_gt / (np.linalg.norm(t_est) * np.linalg.norm(t_gt) + 1e-12)
        errs.append(float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))))
    return errs


def test_the_newest_pose_follows_the_turn(city_turn_onset):
    errs = _direction_errors(city_turn_onset)
    assert len(errs) >= 40
    assert max(errs) <= MAX_NEWEST_DIRECTION_DEG, f"newest keyframe translation off by up to {max(errs):.1f} deg"


def test_without_pnp_the_newest_pose_slides(city_turn_onset, monkeypatch):
    """The counter-check: the same measure fails without the PnP step, so the test above can fail."""
    monkeypatch.setattr(classical, "PNP_PRESOLVE", False)
    errs = _direction_errors(city_turn_onset)
    assert max(errs) > MAX_NEWEST_DIRECTION_DEG, max(errs)
