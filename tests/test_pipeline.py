"""End-to-end SLAM on sequences with known answers: synthetic worlds, the real KITTI and EuRoC clips, bad input.

The synthetic drive is rendered once per session (driving_loop, 150 frames, 640x192, ~112 m).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from dinovo_slam.config import load_config
from dinovo_slam.evaluation import umeyama_alignment
from dinovo_slam.pipeline import Pipeline
from dinovo_slam.trajectory import read_trajectory

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"
KITTI = SHARED / "kitti_odometry_subset"
EUROC = SHARED / "euroc_V1_01_easy_head"


@pytest.fixture(scope="session")
def drive(drive150) -> Path:
    return drive150


def run(data: Path, out: Path, *overrides: str):
    cfg = load_config("default", ["output.save_plot=false", *overrides])
    return Pipeline(cfg, data, out, show_progress=False).run()


def copy_sequence(seq: Path, dst: Path) -> Path:
    """A KITTI-layout copy whose images are symlinks, so single frames can be replaced."""
    root = dst / "copy"
    new = root / "sequences" / "00"
    (new / "image_2").mkdir(parents=True)
    for name in ("calib.txt", "times.txt"):
        (new / name).write_bytes((seq / name).read_bytes())
    (root / "poses").mkdir()
    (root / "poses" / "00.txt").write_bytes((seq.parents[1] / "poses" / "00.txt").read_bytes())
    for img in sorted((seq / "image_2").iterdir()):
        os.symlink(img, new / "image_2" / img.name)
    return new


def test_synthetic_drive_tracked_within_one_percent_of_path(drive, tmp_path):
    result = run(drive, tmp_path)
    m = result.metrics
    assert m["initialized"] and m["frames"] == 150
    assert m["path_length_m"] > 100
    # stated accuracy of the classical frontend + backend on this world: ATE <= 1% of the path length
    assert m["ate_rmse_m"] <= 0.01 * m["path_length_m"], m["ate_rmse_m"]
    traj = read_trajectory(result.run_dir / "trajectory_tum.txt")
    assert len(traj) == 150
    assert (result.run_dir / "map.ply").stat().st_size > 1000
    assert m["backend_stats"]["landmarks"] > 1000


def test_backend_reproduces_the_window_solution_from_the_same_factors(drive):
    """The frontend's live window, solved by the torch BA, and the same factors in iSAM2 agree."""
    import copy

    import torch

    from dinovo_slam.backend import IsamBackend
    from dinovo_slam.data import open_sequence
    from dinovo_slam.frontend import build_frontend
    from dinovo_slam.frontend.ba import bundle_adjust
    from dinovo_slam.frontend.geometry_np import inv_pose

    # host_sigma_ratio=0.1 pins each landmark to its host ray, as the window BA's inverse-depth patches are
    cfg = load_config("default", ["data.end=40", "backend.robust=none", "backend.min_weight=0.05",
                                  "backend.host_sigma_ratio=0.1"])
    seq = open_sequence(drive, cfg.data)
    frontend = build_frontend(cfg.frontend, seq.intrinsics)
    for frame in seq:
        frontend.track(frame)
    g = copy.deepcopy(frontend.graph)
    # the factor set both sides see: usable edges of patches observed in >= 2 frames besides the host
    keep = g.e_w.min(axis=1) >= cfg.backend.min_weight
    g._keep_edges(keep)
    counts = np.bincount(g.rows(g.e_patch), minlength=g.p_id.size)
    g.delete_patches(g.p_id[counts < 2])
    kf = g.keyframes
    index = {f: i for i, f in enumerate(kf)}
    rows = g.rows(g.e_patch)
    dt = torch.float64
    poses = torch.tensor(np.stack([g.pose_cw[f] for f in kf]), dtype=dt)
    fixed = torch.zeros(len(kf), dtype=torch.bool)
    fixed[0] = True  # the gauge; the scale gauge is held by the damping (and by a prior in the backend)
    poses, invd = bundle_adjust(
        poses, torch.tensor(g.p_xy, dtype=dt), torch.tensor(g.p_invd, dtype=dt),
        torch.tensor(seq.intrinsics.as_array(), dtype=dt),
        torch.tensor([index[int(h)] for h in g.p_host[rows]]), torch.tensor([index[int(f)] for f in g.e_frame]),
        torch.tensor(rows), torch.tensor(g.e_xy, dtype=dt), torch.tensor(g.e_w, dtype=dt), fixed,
        iterations=30, damping=1e-6)
    solution = {f: inv_pose(poses[i].numpy()) for f, i in index.items()}
    g.p_invd = invd.numpy()
    # the backend starts from perturbed guesses (all but the two anchors) and must find the same solution
    rng = np.random.default_rng(0)
    guesses = {}
    for f, T in solution.items():
        guesses[f] = T.copy()
        if index[f] >= 2:
            guesses[f][:3, 3] += rng.normal(0, 0.01, 3)
    batch = g.freeze_hosts(sorted(set(int(h) for h in g.p_host)), guesses)
    backend = IsamBackend(cfg.backend, seq.intrinsics)
    backend.add(batch)
    backend.refine(5)
    centres = np.array([solution[f][:3, 3] for f in kf])
    length = np.linalg.norm(np.diff(centres, axis=0), axis=1).sum()
    ours = np.array([backend.pose_wc(f)[:3, 3] for f in kf])
    R, t, s = umeyama_alignment(ours.T, centres.T, with_scale=True)  # gauge freedom only
    diff = np.linalg.norm((s * ours @ R.T + t) - centres, axis=1)
    assert diff.max() < 1e-3 * length, (diff.max(), length, s)


def test_unreadable_frame_mid_sequence_is_skipped(drive, tmp_path):
    seq = copy_sequence(drive, tmp_path)
    bad = seq / "image_2" / "000040.png"
    bad.unlink()
    bad.write_bytes(b"not a png")
    result = run(seq, tmp_path / "out", "data.end=90")
    m = result.metrics
    assert m["status"] == "ok"
    assert m["skipped_frames"] == [40]
    assert m["frames"] == 89
    assert "000040.png" in (result.run_dir / "log.txt").read_text()
    assert len(read_trajectory(result.run_dir / "trajectory_tum.txt")) == 89
    assert m["ate_rmse_m"] <= 0.01 * m["path_length_m"]


def test_blank_frame_is_survived(drive, tmp_path):
    seq = copy_sequence(drive, tmp_path)
    target = seq / "image_2" / "000050.png"
    shape = cv2.imread(str(target)).shape
    target.unlink()
    cv2.imwrite(str(target), np.zeros(shape, np.uint8))
    result = run(seq, tmp_path / "out", "data.end=90")
    m = result.metrics
    assert m["status"] == "ok" and m["frames"] == 90
    assert m["frontend_stats"]["lost_frames"] >= 1
    assert m["ate_rmse_m"] <= 0.02 * m["path_length_m"]


def test_sequence_shorter_than_initialisation(drive, tmp_path):
    result = run(drive, tmp_path, "data.end=5")
    m = result.metrics
    assert m["status"] == "ok" and m["frames"] == 5
    assert m["initialized"] is False
    assert len(read_trajectory(result.run_dir / "trajectory_tum.txt")) == 5
    saved = json.loads((result.run_dir / "metrics.json").read_text())
    assert saved["initialized"] is False


@pytest.mark.skipif(not KITTI.is_dir(), reason="../shared/datasets/kitti_odometry_subset absent")
def test_kitti_subset_ate(tmp_path):
    result = run(KITTI, tmp_path, "output.save_map=false")
    m = result.metrics
    assert m["frames"] == 51 and m["gt_poses"] == 51
    assert len(read_trajectory(result.run_dir / "trajectory_tum.txt")) == 51
    assert m["ate_rmse_m"] <= 0.05, m["ate_rmse_m"]


@pytest.mark.skipif(not EUROC.is_dir(), reason="../shared/datasets/euroc_V1_01_easy_head absent")
def test_euroc_static_head_does_not_invent_motion(tmp_path):
    result = run(EUROC, tmp_path, "output.save_map=false")
    m = result.metrics
    assert m["status"] == "ok" and m["frames"] == 95
    if m["initialized"]:
        assert m["ate_rmse_m"] <= 0.02
    else:
        traj = read_trajectory(result.run_dir / "trajectory_tum.txt")
        assert np.ptp(traj.positions, axis=0).max() < 1e-9  # no motion was invented


def test_correction_moves_the_frontend_window(drive):
    """Backend feedback: corrected poses reach the window; keyframes not given move rigidly with them."""
    from dinovo_slam.data import open_sequence
    from dinovo_slam.frontend import build_frontend

    cfg = load_config("default", ["data.end=30"])
    seq = open_sequence(drive, cfg.data)
    frontend = build_frontend(cfg.frontend, seq.intrinsics)
    for frame in seq:
        frontend.track(frame)
    before = frontend.window_poses_wc()
    shift = np.eye(4)
    shift[:3, 3] = [1.0, 0.0, 0.0]
    given = sorted(before)[-5:]
    frontend.apply_correction({f: shift @ before[f] for f in given})
    after = frontend.window_poses_wc()
    for f in before:  # every window keyframe moved by exactly the correction
        np.testing.assert_allclose(after[f], shift @ before[f], atol=1e-9)
