"""Evaluation: known answers for ATE / RPE / scale, agreement with evo's command line, eval_command output."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dinovo_slam.errors import TrajectoryError
from dinovo_slam.evaluation import apply_sim3, eval_command, evaluate, umeyama_alignment
from dinovo_slam.plotting import plot_trajectories, top_view_axes
from dinovo_slam.trajectory import Trajectory, read_trajectory, write_kitti, write_tum

EVO_BIN = Path(sys.executable).parent
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def ellipse_trajectory(n: int = 100, t0: float = 100.0, dt: float = 0.1) -> Trajectory:
    """A closed 3-D loop sampled at n (even) equal angles: x = 10 cos, y = 4 sin, z = 1.5 sin(3 theta).

    Over a full period with n even, every coordinate's mean and alternating sum (-1)^i p_i vanish, and the
    coordinate covariance is diagonal with distinct entries (50, 8, 1.125): Umeyama is well conditioned.
    Orientations follow the path (yaw) with some roll, so rotation errors are non-trivial.
    """
    theta = 2 * np.pi * np.arange(n) / n
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = np.stack([10 * np.cos(theta), 4 * np.sin(theta), 1.5 * np.sin(3 * theta)], axis=1)
    eul = np.stack([theta + np.pi / 2, 0.1 * np.sin(theta), 0.2 * np.cos(2 * theta)], axis=1)
    poses[:, :3, :3] = Rotation.from_euler("zyx", eul).as_matrix()
    return Trajectory(t0 + dt * np.arange(n), poses)


def similarity(scale: float, seed: int = 7) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = np.eye(4)
    s[:3, :3] = scale * Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    s[:3, 3] = rng.normal(scale=20.0, size=3)
    return s


def with_positions(traj: Trajectory, positions: np.ndarray) -> Trajectory:
    poses = traj.poses.copy()
    poses[:, :3, 3] = positions
    return Trajectory(traj.timestamps.copy(), poses, traj.has_timestamps)


def alternating_offset(traj: Trajectory, magnitude: float = 0.1, seed: int = 3) -> Trajectory:
    """Positions + (-1)^i * magnitude * d for a fixed random unit direction d (rotations untouched)."""
    d = np.random.default_rng(seed).normal(size=3)
    d /= np.linalg.norm(d)
    signs = (-1.0) ** np.arange(len(traj))
    return with_positions(traj, traj.positions + magnitude * signs[:, None] * d)


# --- known answers -------------------------------------------------------------------------------


def test_scaled_rotated_translated_copy_gives_zero_ate():
    gt = ellipse_trajectory()
    est = apply_sim3(gt, similarity(2.5))  # the estimate is 2.5x too large, rotated, shifted
    m = evaluate(est, gt)
    assert m.ate_rmse_m < 1e-6 and m.ate_max_m < 1e-6
    assert m.rpe_trans_rmse_m < 1e-6 and m.rpe_rot_rmse_deg < 1e-6
    # `scale` is what the alignment applies to the estimate to bring it onto the ground truth: 1 / 2.5
    assert m.scale == pytest.approx(1 / 2.5, abs=1e-9)
    assert m.matched_poses == len(gt)
    assert m.association == "time"
    np.testing.assert_allclose(m.alignment_sim3, np.linalg.inv(similarity(2.5)), atol=1e-9)
    np.testing.assert_allclose(m.aligned_estimate.poses, gt.poses, atol=1e-9)


def test_alternating_offset_unaligned_exact():
    gt = ellipse_trajectory()
    est = alternating_offset(gt, 0.1)
    m = evaluate(est, gt, align="none")
    # every pose is exactly 0.1 m off
    assert m.ate_rmse_m == pytest.approx(0.1, abs=1e-12)
    assert m.ate_mean_m == pytest.approx(0.1, abs=1e-12)
    assert m.ate_max_m == pytest.approx(0.1, abs=1e-12)
    # consecutive offsets differ by 0.2 m and the rotations are exact: relative translation error 0.2 m
    assert m.rpe_trans_rmse_m == pytest.approx(0.2, abs=1e-12)
    assert m.rpe_rot_rmse_deg == pytest.approx(0.0, abs=1e-6)
    assert m.scale == 1.0
    np.testing.assert_allclose(m.alignment_sim3, np.eye(4))
    assert m.path_length_m == pytest.approx(gt.path_length)
    assert m.ate_percent_of_path == pytest.approx(100 * 0.1 / gt.path_length)


def test_alternating_offset_sim3_analytic():
    """Derivation. GT p_i has mean 0, variance s2 = mean |p_i|^2, and sum (-1)^i p_i = 0 (ellipse_trajectory);
    the estimate is p_i + e_i, e_i = (-1)^i delta d. Then the estimate has the same mean, its cross-covariance
    with GT is GT's own (diagonal, positive) covariance, so Umeyama's rotation is I and its scale is
    c = tr(Cov_gt) / var_est = s2 / (s2 + delta^2), translation 0. The aligned residual is
    c (p_i + e_i) - p_i = (c - 1) p_i + c e_i, and as p_i . e_i sums to zero,
    RMSE^2 = (c - 1)^2 s2 + c^2 delta^2 = s2 delta^2 / (s2 + delta^2).
    Moving the estimate by any similarity first changes nothing (Sim(3) invariance)."""
    gt = ellipse_trajectory()
    delta = 0.1
    est = alternating_offset(gt, delta)
    s2 = float(np.mean(np.sum(gt.positions**2, axis=1)))
    assert s2 == pytest.approx(50 + 8 + 1.125)
    c = s2 / (s2 + delta**2)
    rmse = np.sqrt((c - 1) ** 2 * s2 + c**2 * delta**2)
    assert rmse == pytest.approx(np.sqrt(s2 * delta**2 / (s2 + delta**2)))

    m = evaluate(est, gt)
    assert m.ate_rmse_m == pytest.approx(rmse, abs=1e-9)
    assert m.scale == pytest.approx(c, abs=1e-12)
    np.testing.assert_allclose(m.alignment_sim3[:3, :3], c * np.eye(3), atol=1e-12)

    moved = apply_sim3(est, similarity(0.37, seed=11))
    m2 = evaluate(moved, gt)
    assert m2.ate_rmse_m == pytest.approx(rmse, abs=1e-9)
    assert m2.scale == pytest.approx(c / 0.37, rel=1e-9)
    assert m2.rpe_rot_rmse_deg < 1e-6


def test_constant_offset_se3_is_zero_but_not_unaligned():
    gt = ellipse_trajectory()
    offset = np.array([3.0, -1.0, 0.5])
    est = with_positions(gt, gt.positions + offset)
    m = evaluate(est, gt, align="se3")
    assert m.ate_rmse_m < 1e-9
    assert m.rpe_trans_rmse_m < 1e-9
    assert m.scale == pytest.approx(1.0, abs=1e-12)
    assert evaluate(est, gt, align="none").ate_rmse_m == pytest.approx(np.linalg.norm(offset), abs=1e-12)
    # a rigid motion is absorbed by se3, but a scale change is not
    rigid = apply_sim3(gt, similarity(1.0, seed=2))
    assert evaluate(rigid, gt, align="se3").ate_rmse_m < 1e-9
    assert evaluate(apply_sim3(gt, similarity(2.0)), gt, align="se3").ate_rmse_m > 1.0


def test_association_by_time_subset_and_tolerance():
    gt = ellipse_trajectory(n=100, dt=0.1)
    est = alternating_offset(gt, 0.1)
    # the estimate covers every other GT pose, stamped 4 ms late: all 50 must associate
    sub = est.subset(np.arange(0, 100, 2))
    late = Trajectory(sub.timestamps + 0.004, sub.poses)
    m = evaluate(late, gt, align="none")
    assert m.matched_poses == 50 and m.association == "time"
    assert m.ate_rmse_m == pytest.approx(0.1, abs=1e-12)
    # 20 ms late with the default 10 ms tolerance: nothing matches
    too_late = Trajectory(sub.timestamps + 0.02, sub.poses, source="est.txt")
    with pytest.raises(TrajectoryError, match="no timestamps of est.txt.*match"):
        evaluate(too_late, gt)


def test_fewer_than_three_matches_is_a_clear_error():
    gt = ellipse_trajectory()
    est = Trajectory(gt.timestamps[[5, 60]], gt.poses[[5, 60]], source="est.txt")
    with pytest.raises(TrajectoryError, match="only 2 poses of est.txt match.*at least 3"):
        evaluate(est, gt)


def test_index_association_without_timestamps():
    gt = ellipse_trajectory()
    est = alternating_offset(gt, 0.1)
    gt_idx = Trajectory(np.arange(len(gt), dtype=float), gt.poses, has_timestamps=False)
    est_idx = Trajectory(np.arange(len(est), dtype=float), est.poses, has_timestamps=False)
    m = evaluate(est_idx, gt_idx, align="none")
    assert m.association == "index" and m.matched_poses == len(gt)
    assert m.ate_rmse_m == pytest.approx(0.1, abs=1e-12)
    with pytest.raises(TrajectoryError, match="associated by index"):
        evaluate(est_idx.subset(np.arange(50)), gt_idx)
    with pytest.raises(TrajectoryError, match="no timestamps"):
        evaluate(est_idx, gt)


def test_bad_alignment_name():
    gt = ellipse_trajectory()
    with pytest.raises(TrajectoryError, match="unknown alignment 'sim2'"):
        evaluate(gt, gt, align="sim2")


def test_umeyama_reexport_recovers_similarity():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 30))
    s = similarity(1.7)
    y = s[:3, :3] @ x + s[:3, 3:4]
    r, t, c = umeyama_alignment(x, y, with_scale=True)
    assert c == pytest.approx(1.7)
    np.testing.assert_allclose(c * r, s[:3, :3], atol=1e-12)
    np.testing.assert_allclose(t, s[:3, 3], atol=1e-12)


# --- agreement with evo's own command line -------------------------------------------------------


def noisy_estimate(gt: Trajectory, seed: int = 0) -> Trajectory:
    """A drifting, noisy, scaled estimate with jittered timestamps and a few poses missing."""
    rng = np.random.default_rng(seed)
    n = len(gt)
    keep = np.sort(rng.choice(n, size=n - 7, replace=False))
    drift = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)
    rot_noise = Rotation.from_rotvec(rng.normal(scale=0.02, size=(n, 3))).as_matrix()
    poses = gt.poses.copy()
    poses[:, :3, 3] += drift
    poses[:, :3, :3] = poses[:, :3, :3] @ rot_noise
    est = apply_sim3(Trajectory(gt.timestamps + rng.uniform(-0.004, 0.004, n), poses), similarity(0.3, 5))
    return est.subset(keep)


def run_evo(tool: str, args: list[str], tmp_path: Path) -> dict:
    from evo.tools import file_interface

    res = tmp_path / f"{tool}_res.zip"
    env = dict(os.environ, HOME=str(tmp_path), MPLBACKEND="Agg")  # evo writes ~/.evo/settings.json
    proc = subprocess.run(
        [str(EVO_BIN / tool), *args, "--save_results", str(res), "--no_warnings"],
        capture_output=True, text=True, env=env, timeout=60,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert re.search(r"rmse\s+\d", proc.stdout)
    return file_interface.load_res_file(str(res)).stats


def test_matches_evo_command_line(tmp_path):
    gt = ellipse_trajectory(n=120)
    est = noisy_estimate(gt)
    gt_file, est_file = write_tum(tmp_path / "gt.txt", gt), write_tum(tmp_path / "est.txt", est)
    m = evaluate(read_trajectory(est_file), read_trajectory(gt_file))
    assert m.matched_poses == len(est)
    assert m.ate_rmse_m > 0.01  # a real, non-trivial error

    ape = run_evo("evo_ape", ["tum", str(gt_file), str(est_file), "-as"], tmp_path)
    assert m.ate_rmse_m == pytest.approx(ape["rmse"], abs=1e-6)
    assert m.ate_mean_m == pytest.approx(ape["mean"], abs=1e-6)
    assert m.ate_median_m == pytest.approx(ape["median"], abs=1e-6)
    assert m.ate_max_m == pytest.approx(ape["max"], abs=1e-6)

    rpe = run_evo("evo_rpe", ["tum", str(gt_file), str(est_file), "-as", "-r", "trans_part",
                              "-d", "1", "-u", "f"], tmp_path)
    assert m.rpe_trans_rmse_m == pytest.approx(rpe["rmse"], abs=1e-6)
    rpe_rot = run_evo("evo_rpe", ["tum", str(gt_file), str(est_file), "-as", "-r", "angle_deg",
                                  "-d", "1", "-u", "f"], tmp_path)
    assert m.rpe_rot_rmse_deg == pytest.approx(rpe_rot["rmse"], abs=1e-6)


# --- eval_command and plotting -------------------------------------------------------------------

ATE_LINE = re.compile(r"^ATE RMSE: (\d+\.\d{6}) m$")


def test_eval_command_prints_and_writes(tmp_path, capsys):
    gt = ellipse_trajectory()
    est = noisy_estimate(gt, seed=1)
    gt_file, est_file = write_tum(tmp_path / "gt.txt", gt), write_tum(tmp_path / "run_est.txt", est)
    expected = evaluate(read_trajectory(est_file), read_trajectory(gt_file))

    assert eval_command(est_file, gt_file) == 0
    out = capsys.readouterr().out.splitlines()
    match = ATE_LINE.match(out[0])
    assert match, out[0]
    assert match.group(1) == f"{expected.ate_rmse_m:.6f}"
    assert out[1].startswith("RPE trans RMSE: ") and out[2].startswith("RPE rot RMSE: ")

    report = json.loads((tmp_path / "run_est_eval.json").read_text())
    assert report["ate_rmse_m"] == pytest.approx(expected.ate_rmse_m, abs=1e-12)
    for key in ("ate_mean_m", "ate_median_m", "ate_max_m", "rpe_trans_rmse_m", "rpe_rot_rmse_deg", "scale",
                "matched_poses", "path_length_m", "ate_percent_of_path"):
        assert key in report
    assert (tmp_path / "run_est_eval.png").read_bytes()[:8] == PNG_MAGIC

    out_dir = tmp_path / "elsewhere"
    assert eval_command(est_file, gt_file, json_out=True, out_dir=out_dir) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["ate_rmse_m"] == pytest.approx(expected.ate_rmse_m, abs=1e-12)
    assert printed == json.loads((out_dir / "run_est_eval.json").read_text())
    assert (out_dir / "run_est_eval.png").read_bytes()[:8] == PNG_MAGIC


def test_eval_command_kitti_by_index_and_with_times(tmp_path, capsys):
    gt = ellipse_trajectory()
    est = alternating_offset(apply_sim3(gt, similarity(3.0)), 0.3)
    gt_file, est_file = write_kitti(tmp_path / "gt.txt", gt), write_kitti(tmp_path / "est.txt", est)
    assert eval_command(est_file, gt_file, json_out=True) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["association"] == "index" and report["matched_poses"] == len(gt)
    assert report["ate_rmse_m"] > 0

    # KITTI estimate vs TUM ground truth: the estimate needs its times
    tum_gt = write_tum(tmp_path / "gt_tum.txt", gt)
    times = tmp_path / "times.txt"
    times.write_text("".join(f"{float(t)!r}\n" for t in gt.timestamps))
    assert eval_command(est_file, tum_gt, est_times=times, json_out=True) == 0
    with_times = json.loads(capsys.readouterr().out)
    assert with_times["association"] == "time"
    assert with_times["ate_rmse_m"] == pytest.approx(report["ate_rmse_m"], abs=1e-9)
    assert eval_command(est_file, tum_gt) == 1
    assert "no timestamps" in capsys.readouterr().err


def test_eval_command_reports_bad_input(tmp_path, capsys):
    bad = tmp_path / "est.txt"
    bad.write_text("0 1 2\n")
    gt_file = write_tum(tmp_path / "gt.txt", ellipse_trajectory())
    assert eval_command(bad, gt_file) == 1
    err = capsys.readouterr().err
    assert f"{bad}:1:" in err
    assert not (tmp_path / "est_eval.json").exists()


def test_top_view_axes():
    gt = ellipse_trajectory()  # extents x 20, y 8, z 3
    assert top_view_axes(gt.positions) == (0, 1)
    cam = gt.positions[:, [0, 2, 1]]  # camera convention: y (down) is the small one
    assert top_view_axes(cam) == (0, 2)


def test_plot_without_and_with_ground_truth(tmp_path):
    gt = ellipse_trajectory()
    est = apply_sim3(alternating_offset(gt, 0.05), similarity(2.0))
    p1 = plot_trajectories(tmp_path / "a.png", None, est, title="estimate only")
    p2 = plot_trajectories(tmp_path / "sub" / "b.png", gt, est, title="aligned")
    p3 = plot_trajectories(tmp_path / "c.png", gt, est, aligned=False)
    for p in (p1, p2, p3):
        assert p.read_bytes()[:8] == PNG_MAGIC
