"""Where a frame joining the training unroll starts (objective._join_pose)."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from dinovo_slam.frontend.lie import se3_exp, se3_inv, se3_log
from dinovo_slam.train.objective import ObjectiveConfig, _join_pose

STEP = torch.tensor([0.1, -0.02, 0.5, 0.01, 0.03, -0.02], dtype=torch.float64)  # one frame's motion (t, w)


def _constant_velocity(n: int) -> torch.Tensor:
    return torch.stack([se3_exp(k * STEP) for k in range(n)])  # world-to-camera poses


def _error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(se3_log(a @ se3_inv(b)).norm())


def test_the_motion_model_predicts_a_constant_velocity_drive_and_the_previous_pose_does_not():
    poses = _constant_velocity(5)
    cfg = ObjectiveConfig(join_pose="motion", join_damping=1.0)
    # the trivial baseline is DPVO's join (the previous pose): one frame's motion off
    previous = _error(_join_pose(poses, 4, dataclasses.replace(cfg, join_pose="previous")), poses[4])
    motion = _error(_join_pose(poses, 4, cfg), poses[4])
    assert previous == pytest.approx(float(STEP.norm()), rel=1e-6)
    assert motion < 1e-9
    # damped: half-way between the two (DPVO's run-time model, damping 0.5)
    half = _join_pose(poses, 4, dataclasses.replace(cfg, join_damping=0.5))
    assert _error(half, se3_exp(3.5 * STEP)) < 1e-9


def test_a_frame_joining_after_one_frame_starts_at_it_and_unknown_modes_fail():
    poses = _constant_velocity(3)
    assert torch.equal(_join_pose(poses, 1, ObjectiveConfig(join_pose="motion")), poses[0])
    with pytest.raises(ValueError, match="join_pose"):
        _join_pose(poses, 2, ObjectiveConfig(join_pose="sideways"))
