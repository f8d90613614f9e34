"""The Sim(3) pose graph closing a synthetic loop with known rotation and scale drift."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from dinovo_slam.backend.pose_graph import (PoseGraphSigmas, from_similarity3, optimize_pose_graph, sim3_exp,
                                            to_similarity3)
from dinovo_slam.types import LoopConstraint

N = 40
RADIUS = 20.0


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def circle(n: int = N, radius: float = RADIUS) -> list[np.ndarray]:
    """T_wc of a camera driving a circle in the x-z plane (y down), looking along the direction of travel."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        T = np.eye(4)
        T[:3, :3] = rot_y(-a)
        T[:3, 3] = [radius * (1 - np.cos(a)), 0.0, radius * np.sin(a)]
        out.append(T)
    return out


def drifted(gt: list[np.ndarray], yaw_bias: float, scale_rate: float) -> list[np.ndarray]:
    """Chain the true relative motions with a yaw bias and a growing scale, as visual odometry drifts."""
    out = [gt[0].copy()]
    for k in range(1, N):
        rel = np.linalg.inv(gt[k - 1]) @ gt[k]
        noisy = np.eye(4)
        noisy[:3, :3] = rel[:3, :3] @ rot_y(yaw_bias)
        noisy[:3, 3] = rel[:3, 3] * scale_rate ** k
        out.append(out[-1] @ noisy)
    return out


def test_similarity3_conversion_round_trips() -> None:
    M = np.eye(4)
    M[:3, :3] = 2.5 * rot_y(0.4)
    M[:3, 3] = [1.0, -2.0, 3.0]
    np.testing.assert_allclose(from_similarity3(to_similarity3(M)), M, atol=1e-12)
    p = np.array([0.5, 1.0, -2.0])
    np.testing.assert_allclose(to_similarity3(M).transformFrom(p), M[:3, :3] @ p + M[:3, 3], atol=1e-12)


def test_pose_graph_closes_a_drifted_loop() -> None:
    gt = circle()
    scale_rate = 1.004
    est = drifted(gt, yaw_bias=0.004, scale_rate=scale_rate)
    poses = {k: est[k] for k in range(N)}
    # the loop as a 3-D-3-D Sim(3) would measure it: the last frame's local map is scale_rate^(N-1) too big
    rel = np.linalg.inv(gt[0]) @ gt[N - 1]
    loop = LoopConstraint(0, N - 1, rel[:3, :3], rel[:3, 3], 1.0 / scale_rate ** (N - 1), 50, "classical")
    before = max(np.linalg.norm(est[k][:3, 3] - gt[k][:3, 3]) for k in range(N))
    res = optimize_pose_graph(poses, [loop])
    after = max(np.linalg.norm(res.poses_wc[k][:3, 3] - gt[k][:3, 3]) for k in range(N))
    assert before > 2.0  # the drift is real
    assert after < 0.1 * before
    np.testing.assert_allclose(res.poses_wc[0], gt[0], atol=1e-6)  # gauge held
    # the per-frame scales undo the drift: the last frame's structure shrinks by about the loop's scale
    assert res.scales[N - 1] == pytest.approx(1.0 / scale_rate ** (N - 1), rel=0.02)
    assert res.error_after < 0.05 * res.error_before
    assert res.loop_residuals[0] < 1.0


def test_robust_kernel_limits_a_false_loop() -> None:
    gt = circle()
    poses = {k: gt[k] for k in range(N)}  # a perfect map
    wrong = np.eye(4)
    wrong[:3, 3] = [15.0, 0.0, 0.0]  # claims frame 20 sits 15 m beside frame 0's (it is 40 m away)
    bad = LoopConstraint(0, 20, wrong[:3, :3], wrong[:3, 3], 1.0, 40, "classical")
    plain = optimize_pose_graph(poses, [bad], PoseGraphSigmas(loop_huber_k=1e6))
    robust = optimize_pose_graph(poses, [bad])
    err = lambda r: max(np.linalg.norm(r.poses_wc[k][:3, 3] - gt[k][:3, 3]) for k in range(N))  # noqa: E731
    assert err(robust) < 0.7 * err(plain)
    assert robust.loop_residuals[0] > 3.0  # and the solution says the loop does not fit


def test_pose_graph_rejects_unknown_frames() -> None:
    poses = {k: T for k, T in enumerate(circle())}
    with pytest.raises(ValueError, match="not in the pose graph"):
        optimize_pose_graph(poses, [LoopConstraint(0, 99, np.eye(3), np.zeros(3), 1.0, 30, "classical")])


def test_a_long_graph_solved_over_chains_matches_the_full_solution(monkeypatch) -> None:
    """Above REDUCE_ABOVE frames the graph is solved over every CHAIN_FRAMES-th frame and the loop ends, the
    frames between following their chain: the correction matches the graph over every frame."""
    import dinovo_slam.backend.pose_graph as pg

    n = 1200
    gt = circle(n, 200.0)
    est = [gt[0].copy()]
    for k in range(1, n):
        rel = np.linalg.inv(gt[k - 1]) @ gt[k]
        rel[:3, :3] = rel[:3, :3] @ rot_y(0.0004)
        rel[:3, 3] *= 1.0003 ** k
        est.append(est[-1] @ rel)
    poses = {k: est[k] for k in range(n)}
    loops = []
    for j, i in ((n - 1, 0), (n - 301, 899 - 600)):  # the loop's end, and one across it
        rel = np.linalg.inv(gt[i]) @ gt[j]
        loops.append(LoopConstraint(i, j, rel[:3, :3], rel[:3, 3], 1.0, 80, "classical", measures_scale=False))
    reduced = optimize_pose_graph(poses, loops)
    monkeypatch.setattr(pg, "REDUCE_ABOVE", 10**9)
    full = optimize_pose_graph(poses, loops)
    corr = np.array([np.linalg.norm(full.poses_wc[k][:3, 3] - est[k][:3, 3]) for k in range(n)])
    diff = np.array([np.linalg.norm(reduced.poses_wc[k][:3, 3] - full.poses_wc[k][:3, 3]) for k in range(n)])
    assert corr.max() > 5.0  # the drift the loops undo (the baseline: the uncorrected map)
    assert diff.max() < 0.05 * corr.max() and np.median(diff) < 0.02 * np.median(corr)
    s_red = np.array([reduced.scales[k] for k in range(n)])
    s_full = np.array([full.scales[k] for k in range(n)])
    assert np.abs(np.log(s_red / s_full)).max() < 0.05 * np.abs(np.log(s_full)).max()
    assert len(reduced.loop_residuals) == 2


def test_the_batched_sim3_exponential_is_gtsams() -> None:
    """sim3_exp (one array operation for every frame inside the chains) against Similarity3.Expmap, over
    both of gtsam's branches: tiny rotations and scales take its series."""
    rng = np.random.default_rng(3)
    for size in (1e-7, 1e-3, 0.1, 1.0):
        v = rng.normal(size=(60, 7)) * size
        v[::3, 6] = 0.0  # no scale change
        v[::4, :3] = 0.0  # no rotation
        got = sim3_exp(v)
        want = np.stack([from_similarity3(gtsam.Similarity3.Expmap(x)) for x in v])
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
