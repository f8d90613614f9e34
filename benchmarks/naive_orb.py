"""Naive ORB two-frame odometry: the classical floor a SLAM system must beat, and the trivial one below it.

For each consecutive frame pair: ORB features (cv2.ORB_create(2000)), brute-force Hamming matching with
Lowe's ratio test (0.75), cv2.findEssentialMat (RANSAC) + cv2.recoverPose, relative poses chained with a unit step
(monocular: no scale; the Sim(3) alignment of the evaluation fixes it once for the whole trajectory). A pair
that gives no pose (too few matches or inliers) repeats the previous relative motion. No window, no map, no
bundle adjustment. The sequence is read with the project's reader (`dinovo_slam.data.open_sequence`, the
same images and intrinsics `dinovo run` gets), the trajectory is written in TUM format and scored with
`dinovo_slam.evaluation.evaluate` (ATE RMSE after Sim(3) alignment). Beside it, the constant-velocity
straight line (`constant_velocity_ate`) on the same ground truth. frames/s is end to end: opening the
sequence, reading and converting every image, features, matching and pose; not the evaluation.

    .venv/bin/python benchmarks/naive_orb.py                       # KITTI 06 clip in ../shared/datasets
    .venv/bin/python benchmarks/naive_orb.py DATA [--end N] [--traj FILE] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from dinovo_slam.config import DataConfig
from dinovo_slam.data import open_sequence
from dinovo_slam.evaluation import constant_velocity_ate, evaluate
from dinovo_slam.trajectory import Trajectory, write_tum

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "datasets" / "kitti_odometry_subset"
MIN_INLIERS = 15  # fewer inliers of recoverPose than this: the pair gives no pose
RATIO = 0.75  # Lowe's ratio test. Cross-check instead: one pair of the KITTI 06 clip (39-40) comes out 7.5 deg
# and sideways, ATE 1.42 m instead of 0.35 m (ratio 0.8: 0.65 m)


def relative_pose(prev: tuple, cur: tuple, K: np.ndarray, matcher: cv2.DescriptorMatcher) -> np.ndarray | None:
    """T_cur_prev (4x4, unit translation) from two (keypoints, descriptors) sets, or None."""
    (kp0, des0), (kp1, des1) = prev, cur
    if des0 is None or des1 is None:
        return None
    matches = [m[0] for m in matcher.knnMatch(des0, des1, k=2) if len(m) == 2 and m[0].distance < RATIO * m[1].distance]
    if len(matches) < 8:
        return None
    p0 = np.float64([kp0[m.queryIdx].pt for m in matches])
    p1 = np.float64([kp1[m.trainIdx].pt for m in matches])
    try:
        E, mask = cv2.findEssentialMat(p0, p1, K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
        if E is None or E.shape != (3, 3):
            return None
        inliers, R, t, _ = cv2.recoverPose(E, p0, p1, K, mask=mask)
    except cv2.error:  # a degenerate sample (the five-point solver's polynomial): no pose for this pair
        return None
    if inliers < MIN_INLIERS:
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t.ravel() / max(np.linalg.norm(t), 1e-12)
    return T


def run(data: Path, traj_path: Path | None = None, end: int | None = None) -> dict:
    """Odometry over the sequence; writes the TUM trajectory (default runs/naive_orb/<sequence>/) and returns
    the report."""
    t0 = time.perf_counter()
    seq = open_sequence(data, DataConfig(end=end))
    K = seq.intrinsics.matrix()
    orb, matcher = cv2.ORB_create(2000), cv2.BFMatcher(cv2.NORM_HAMMING)
    poses, step, prev, failed = [np.eye(4)], np.eye(4), None, 0
    for frame in seq:
        grey = cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY)
        cur = orb.detectAndCompute(grey, None)
        if prev is not None:
            T = relative_pose(prev, cur, K, matcher)
            failed += T is None
            step = step if T is None else np.linalg.inv(T)  # T_prev_cur: the motion in the previous camera
            poses.append(poses[-1] @ step)  # T_wc_cur = T_wc_prev T_prev_cur
        prev = cur
    wall = time.perf_counter() - t0
    traj_path = traj_path or ROOT / "runs" / "naive_orb" / seq.name / "trajectory_tum.txt"
    est = Trajectory(seq.timestamps, np.stack(poses), source=str(traj_path))
    traj_path.parent.mkdir(parents=True, exist_ok=True)
    write_tum(traj_path, est)
    report = {"method": "naive_orb", "sequence": str(seq.path), "frames": len(seq), "pairs_without_pose": failed,
              "wall_s": round(wall, 3), "fps": round(len(seq) / wall, 2), "trajectory": str(traj_path),
              "ate_rmse_m": None, "path_length_m": None, "ate_percent_of_path": None, "scale": None,
              "constant_velocity_ate_rmse_m": None}
    gt = seq.ground_truth()
    if gt is not None:
        m = evaluate(est, Trajectory(gt[0], gt[1], source="ground truth"))
        report.update(ate_rmse_m=m.ate_rmse_m, path_length_m=m.path_length_m,
                      ate_percent_of_path=m.ate_percent_of_path, scale=m.scale,
                      constant_velocity_ate_rmse_m=constant_velocity_ate(gt[1][:, :3, 3], gt[0]))
    return report


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", type=Path, nargs="?", default=DEFAULT_DATA, help="sequence (default: KITTI 06 clip)")
    ap.add_argument("--end", type=int, default=None, help="stop before this frame (data.end)")
    ap.add_argument("--traj", type=Path, default=None,
                    help="TUM trajectory to write (default: runs/naive_orb/<sequence>/trajectory_tum.txt)")
    ap.add_argument("--json", type=Path, default=None, help="also write the report to this JSON file")
    args = ap.parse_args(argv)
    report = run(args.data, args.traj, args.end)
    text = json.dumps(report, indent=2)
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
