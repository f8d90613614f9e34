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
from dinovo_slam.evaluation import constant_velocity_ate, umeyama_alignment
from dinovo_slam.pipeline import Pipeline
from dinovo_slam.trajectory import Trajectory, read_trajectory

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


def kitti_ground_truth(seq: Path) -> Trajectory:
    rows = np.loadtxt(seq.parents[1] / "poses" / f"{seq.name}.txt")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return Trajectory(np.loadtxt(seq / "times.txt")[: len(rows)], poses)


def constant_velocity_baseline(seq: Path, traj: Trajectory) -> float:
    """ATE of the constant-velocity line on the ground truth of the frames `traj` holds (KITTI layout)."""
    gt = kitti_ground_truth(seq)
    idx = np.abs(gt.timestamps[:, None] - traj.timestamps[None, :]).argmin(axis=0)
    assert np.abs(gt.timestamps[idx] - traj.timestamps).max() < 1e-3
    return constant_velocity_ate(gt.positions[idx], gt.timestamps[idx])


def test_synthetic_drive_tracked_within_one_percent_of_path(drive, default_run150):
    result = default_run150
    m = result.metrics
    assert m["initialized"] and m["frames"] == 150
    assert m["path_length_m"] > 100
    traj = read_trajectory(result.run_dir / "trajectory_tum.txt")
    assert len(traj) == 150
    # stated accuracy of the classical frontend + backend on this world: ATE <= 1% of the path length, well
    # under half the constant-velocity line's (12.3 % of the path; measured 0.4 m of 112 m vs 13.7 m)
    cv = constant_velocity_baseline(drive, traj)
    assert m["ate_rmse_m"] <= min(0.01 * m["path_length_m"], 0.5 * cv), (m["ate_rmse_m"], m["path_length_m"], cv)
    assert (result.run_dir / "map.ply").stat().st_size > 1000
    assert m["backend_stats"]["landmarks"] > 1000


def test_backend_reproduces_the_window_solution_from_the_same_factors(drive):
    """The frontend's live window, solved by the torch BA, and the same factors in iSAM2 agree."""
    import copy
    import inspect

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
    dt = torch.float64
    poses = torch.tensor(np.stack([g.pose_cw[f] for f in kf]), dtype=dt)
    fixed = torch.zeros(len(kf), dtype=torch.bool)
    fixed[0] = True  # the gauge; the scale gauge is held by the damping (and by a prior in the backend)
    K = torch.tensor(seq.intrinsics.as_array(), dtype=dt)

    def solve(start):
        rows = g.rows(g.e_patch)
        return bundle_adjust(
            start, torch.tensor(g.p_xy, dtype=dt), torch.tensor(g.p_invd, dtype=dt), K,
            torch.tensor([index[int(h)] for h in g.p_host[rows]]), torch.tensor([index[int(f)] for f in g.e_frame]),
            torch.tensor(rows), torch.tensor(g.e_xy, dtype=dt), torch.tensor(g.e_w, dtype=dt), fixed,
            iterations=30, damping=1e-6)

    bounds = inspect.signature(bundle_adjust).parameters
    lo, hi = bounds["min_inv_depth"].default, bounds["max_inv_depth"].default

    def at_bound(invd):
        return ((invd <= lo * (1 + 1e-4)) | (invd >= hi * (1 - 1e-4))).numpy()

    poses_ba, invd = solve(poses)
    # a patch the torch BA leaves at its inverse-depth bound is not at a stationary point of the unbounded
    # problem iSAM2 solves (one patch at 1e-4 moved the poses by 0.076 of 2.7 m): both solve without it
    if at_bound(invd).any():
        g.delete_patches(g.p_id[at_bound(invd)])
        poses_ba, invd = solve(poses)
    assert not at_bound(invd).any()
    poses = poses_ba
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
    traj = read_trajectory(result.run_dir / "trajectory_tum.txt")
    assert len(traj) == 89
    cv = constant_velocity_baseline(seq, traj)  # ~12.7 % of the path
    assert m["ate_rmse_m"] <= min(0.01 * m["path_length_m"], 0.5 * cv), (m["ate_rmse_m"], m["path_length_m"], cv)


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
    cv = constant_velocity_baseline(seq, read_trajectory(result.run_dir / "trajectory_tum.txt"))  # ~12.7 %
    assert m["ate_rmse_m"] <= min(0.02 * m["path_length_m"], 0.5 * cv), (m["ate_rmse_m"], m["path_length_m"], cv)


def test_sequence_shorter_than_initialisation(drive, tmp_path):
    result = run(drive, tmp_path, "data.end=5")
    m = result.metrics
    assert m["status"] == "ok" and m["frames"] == 5
    assert m["initialized"] is False
    assert len(read_trajectory(result.run_dir / "trajectory_tum.txt")) == 5
    saved = json.loads((result.run_dir / "metrics.json").read_text())
    assert saved["initialized"] is False


KITTI_ROT_WINDOW = 20  # frames (~24 m, 2 s): windows short enough to be many, long enough to turn ~0.8 deg


def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def relative_rotations_deg(poses: np.ndarray, gt_poses: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Per window (frames a, a + window): the error angle of the estimated relative rotation against the
    ground truth's, and the ground truth's rotation angle (the error of any estimate that does not rotate)."""
    err, true = [], []
    for a in range(len(poses) - window):
        R_gt = gt_poses[a, :3, :3].T @ gt_poses[a + window, :3, :3]
        R_est = poses[a, :3, :3].T @ poses[a + window, :3, :3]
        err.append(rotation_deg(R_gt.T @ R_est))
        true.append(rotation_deg(R_gt))
    return np.array(err), np.array(true)


@pytest.mark.skipif(not KITTI.is_dir(), reason="../shared/datasets/kitti_odometry_subset absent")
def test_kitti_subset_relative_rotation_beats_half_the_constant_velocity_line(tmp_path):
    """KITTI 06, frames 0-50: ~60 m of nearly straight road (the heading changes by ~1.3 degrees in all).

    The ATE does not discriminate here: the constant-velocity line scores 0.056 m (the speed is constant
    to 0.5 %) and the system 0.038 m (0.67 of it), so no ATE bound at half the line's error can hold; none is
    asserted. What the line cannot do is turn: it keeps one orientation, so its relative-rotation error over
    a window is the whole true rotation there. The system must recover the small turns to within half of
    that (RMS over all 20-frame windows; measured 0.29 vs 0.78 degrees, 0.37 of the line's error).
    """
    result = run(KITTI, tmp_path, "output.save_map=false")
    m = result.metrics
    assert m["frames"] == 51 and m["gt_poses"] == 51
    est = read_trajectory(result.run_dir / "trajectory_tum.txt")
    assert len(est) == 51
    seq = KITTI / "sequences" / "06"
    gt = kitti_ground_truth(seq)
    err, true = relative_rotations_deg(est.poses, gt.poses, KITTI_ROT_WINDOW)
    rms_err, rms_line = float(np.sqrt(np.mean(err ** 2))), float(np.sqrt(np.mean(true ** 2)))
    assert rms_line > 0.5, rms_line  # the clip turns enough for the comparison to mean something
    assert rms_err <= 0.5 * rms_line, (
        f"relative rotation over {KITTI_ROT_WINDOW}-frame windows: RMS error {rms_err:.3f} deg; the "
        f"constant-velocity line (no rotation) {rms_line:.3f} deg; bound: half of it")


EUROC_MAX_MOTION_OF_DEPTH = 0.01  # camera extent / median scene depth an estimate may show on a static camera


def invented_motion(positions: np.ndarray, median_depth: float) -> float:
    """The estimate's own motion, scale-free: the largest extent of its camera positions over the median
    depth of its own map (monocular units cancel)."""
    return float(np.ptp(np.asarray(positions, np.float64), axis=0).max() / median_depth)


def static_camera_problem(initialized: bool, positions: np.ndarray, median_depth: float | None) -> str | None:
    """None if the estimate of a static camera invents no motion, else what is wrong.

    Not initialised: every frame must keep the first pose. Initialised: the camera may move at most
    EUROC_MAX_MOTION_OF_DEPTH of the scene depth. EuRoC's true motion over these frames spans 2.5 mm (passes
    for any scene deeper than 25 cm); at EuRoC's fx ~ 458 px, 1 % of the depth is under 5 px of parallax, less
    than the 6 px the frontend needs to initialise, so an estimate over the bound invented its motion.
    """
    if not initialized:
        extent = float(np.ptp(positions, axis=0).max())
        return None if extent < 1e-9 else f"not initialised, yet the camera moves {extent:g}"
    if median_depth is None or not median_depth > 0:
        return f"initialised without a map depth ({median_depth})"
    ratio = invented_motion(positions, median_depth)
    return None if ratio <= EUROC_MAX_MOTION_OF_DEPTH else (
        f"the camera moves {ratio:.4f} of the scene depth (bound {EUROC_MAX_MOTION_OF_DEPTH})")


def euroc_ground_truth() -> Trajectory:
    """The camera ground truth at the clip's frames (the file covers the whole sequence; frames 21-94)."""
    from scipy.spatial.transform import Rotation

    rows = np.loadtxt(EUROC / "leftcam_groundtruth.csv", delimiter=",", comments="#")
    frames_ns = np.loadtxt(EUROC / "mav0" / "cam0" / "data.csv", delimiter=",", comments="#", usecols=0)
    rows = rows[np.abs(rows[:, :1] - frames_ns[None, :]).min(axis=1) < 1e6]  # within 1 ms of a frame
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, 3] = rows[:, 1:4]
    poses[:, :3, :3] = Rotation.from_quat(rows[:, [5, 6, 7, 4]]).as_matrix()
    return Trajectory(rows[:, 0] * 1e-9, poses)


@pytest.mark.skipif(not EUROC.is_dir(), reason="../shared/datasets/euroc_V1_01_easy_head absent")
def test_euroc_static_head_does_not_invent_motion(tmp_path):
    """The camera is still (its ground truth spans 2.5 mm, 1.5 cm of jittery path), so a Sim(3)-aligned
    ATE says nothing (any trajectory shrinks onto it, a 1.5 m random walk scores 0.8 mm): the estimate's own
    motion is checked instead, against its own map's depth. Measured: the frontend does not initialise (too
    little parallax) and keeps the first pose."""
    from dinovo_slam.map_io import load_map

    result = run(EUROC, tmp_path)  # the map is saved: its depth is the scale of any motion estimated
    m = result.metrics
    assert m["status"] == "ok" and m["frames"] == 95
    traj = read_trajectory(result.run_dir / "trajectory_tum.txt")
    assert len(traj) == 95
    depth = None
    if m["initialized"]:
        mp = load_map(result.run_dir)
        depth = float(np.median(np.linalg.norm(mp.points_w - mp.poses_wc[:, :3, 3].mean(axis=0), axis=1)))
    problem = static_camera_problem(m["initialized"], traj.positions, depth)
    assert problem is None, problem


@pytest.mark.skipif(not EUROC.is_dir(), reason="../shared/datasets/euroc_V1_01_easy_head absent")
def test_euroc_static_check_rejects_a_random_walk():
    """The counter-check: a random walk passes the old check (Sim(3) ATE <= 0.02 m against the 2.5 mm
    ground truth) yet fails the new one, initialised or not."""
    from dinovo_slam.evaluation import evaluate

    gt = euroc_ground_truth()
    assert len(gt) == 74 and np.ptp(gt.positions, axis=0).max() < 3e-3  # the camera is still
    rng = np.random.default_rng(0)
    # unit median depth (the monocular convention); 0.2 % of it per frame: ~0.9 px of parallax a frame
    walk = np.cumsum(rng.normal(0.0, 0.002, (len(gt), 3)), axis=0)
    poses = gt.poses.copy()
    poses[:, :3, 3] = walk
    old = evaluate(Trajectory(gt.timestamps, poses), gt)
    assert old.ate_rmse_m <= 0.02  # the old assertion passed it
    assert static_camera_problem(True, walk, 1.0) is not None
    assert static_camera_problem(False, walk, None) is not None
    assert static_camera_problem(False, np.zeros_like(walk), None) is None  # the first pose kept: passes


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
