"""Small GTSAM helpers of the backend: pose conversion, noise models, the gauge/scale priors.

Nothing here keeps state; `isam_backend.py` decides when each is used.
"""
from __future__ import annotations

from collections.abc import Mapping

import gtsam
import numpy as np

from dinovo_slam.types import Intrinsics

# ---- named safeguards (see the module docstring of isam_backend.py for why each exists) ----------------
GAUGE_SIGMA_ROT = 1e-4  # rad: the first frame's pose prior (tight: it fixes rotation and position)
GAUGE_SIGMA_TRANS = 1e-4  # map units
SCALE_SIGMA_ALONG = 1e-3  # x baseline: second frame's position along the first-to-second baseline (tight)
SCALE_SIGMA_ACROSS = 10.0  # x baseline: across the baseline (loose: the data decide the direction)
SCALE_SIGMA_ROT = 1.0  # rad: second frame's rotation (loose)
MIN_SCALE_BASELINE = 1e-6  # map units: a frame this close to the first one cannot fix the scale
WEAK_POSE_SIGMA_ROT = 1.0  # rad: every other frame, so a frame seen by too few edges stays determined
WEAK_POSE_SIGMA_TRANS = 10.0  # map units
# Every landmark gets an isotropic prior of sigma = depth * LANDMARK_PRIOR_PIXELS * pixel_sigma / f
# (`backend.landmark_prior_px` overrides it), i.e. as weak as the lateral constraint of one observation blown
# up to 2000 px: a landmark with no parallax keeps a solvable 3x3 block, while its pull on a landmark that has
# parallax stays far below the data's (in the synthetic tests: landmark bias < 1e-3 of the initial depth
# error). 5000 px was measured too weak: on the city world iSAM2 threw IndeterminantLinearSystem on ordinary
# two-observation landmarks near the image border in a turn, and the batches lost that way (500+ factors
# each) doubled the map's scale; 2000: none there. On the 4,500-frame city tour 2000 px is too weak after the
# first loop corrections (27 batches lost in 800 frames with kitti_loop, 143 with backend.active_keyframes
# =200); 200 px: none, and a map worker twice as fast, but the noise-free tests' 1e-3 exactness is lost.
LANDMARK_PRIOR_PIXELS = 2000.0
POSE_CHECK_TOL = 1e-4  # how far from a rotation a guess's 3x3 block may be before it is refused


def calibration(intr: Intrinsics) -> gtsam.Cal3_S2:
    return gtsam.Cal3_S2(float(intr.fx), float(intr.fy), 0.0, float(intr.cx), float(intr.cy))


def checked_pose(T: object, what: str) -> np.ndarray:
    """A 4x4 rigid transform as float64, its rotation re-orthonormalised; ValueError naming `what` if not one."""
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ValueError(f"{what}: expected a finite 4x4 pose matrix, got shape {M.shape}")
    R = M[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > POSE_CHECK_TOL or np.linalg.det(R) <= 0.0 or \
            np.abs(M[3] - [0.0, 0.0, 0.0, 1.0]).max() > POSE_CHECK_TOL:
        raise ValueError(f"{what}: the pose matrix is not a rigid transform (rotation not orthonormal)")
    U, _, Vt = np.linalg.svd(R)
    out = np.eye(4)
    out[:3, :3] = U @ Vt
    out[:3, 3] = M[:3, 3]
    return out


def checked_poses(poses: Mapping[int, object], what: str) -> dict[int, np.ndarray]:
    """`checked_pose` for many frames at once (a correction passes every keyframe of a long map: one by one,
    the checks took 7.5 s of the 4,500-frame tour's re-seeds); ValueError naming the first bad frame."""
    ids = [int(f) for f in poses]
    if not ids:
        return {}
    M = np.stack([np.asarray(T, dtype=np.float64) for T in poses.values()]) if all(
        np.shape(T) == (4, 4) for T in poses.values()) else None
    if M is None or not np.isfinite(M).all():
        bad = next(f for f, T in zip(ids, poses.values())
                   if np.shape(T) != (4, 4) or not np.all(np.isfinite(np.asarray(T, dtype=np.float64))))
        checked_pose(poses[bad], f"{what} {bad}")  # raises, with the frame's own message
    R = M[:, :3, :3]
    off = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    bad = (off > POSE_CHECK_TOL) | (np.linalg.det(R) <= 0.0) | (np.abs(M[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
                                                                 > POSE_CHECK_TOL)
    if bad.any():
        f = ids[int(np.flatnonzero(bad)[0])]
        checked_pose(poses[f], f"{what} {f}")
    U, _, Vt = np.linalg.svd(R)
    out = np.zeros_like(M)
    out[:, :3, :3] = U @ Vt
    out[:, :3, 3] = M[:, :3, 3]
    out[:, 3, 3] = 1.0
    return dict(zip(ids, out))


def pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), gtsam.Point3(T[:3, 3]))


def robust_kernel(kind: str, k: float) -> object | None:
    if kind == "huber":
        return gtsam.noiseModel.mEstimator.Huber.Create(k)
    if kind == "cauchy":
        return gtsam.noiseModel.mEstimator.Cauchy.Create(k)
    if kind == "none":
        return None
    raise ValueError(f"backend.robust: unknown robust kernel '{kind}' (huber | cauchy | none)")


def pixel_noise(sigmas: np.ndarray, kernel: object | None) -> gtsam.noiseModel.Base:
    """Per-axis pixel sigmas, wrapped in the robust kernel (sigma-units threshold) when there is one."""
    base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=np.float64))
    return base if kernel is None else gtsam.noiseModel.Robust.Create(kernel, base)


def pose_sigmas(rot: float, trans: float) -> np.ndarray:
    """GTSAM's Pose3 tangent order: rotation (3) then translation (3)."""
    return np.array([rot, rot, rot, trans, trans, trans], dtype=np.float64)


def gauge_prior(key: int, T_wc: np.ndarray) -> gtsam.PriorFactorPose3:
    noise = gtsam.noiseModel.Diagonal.Sigmas(pose_sigmas(GAUGE_SIGMA_ROT, GAUGE_SIGMA_TRANS))
    return gtsam.PriorFactorPose3(key, pose3(T_wc), noise)


def weak_pose_prior(key: int, T_wc: np.ndarray) -> gtsam.PriorFactorPose3:
    noise = gtsam.noiseModel.Diagonal.Sigmas(pose_sigmas(WEAK_POSE_SIGMA_ROT, WEAK_POSE_SIGMA_TRANS))
    return gtsam.PriorFactorPose3(key, pose3(T_wc), noise)


def baseline(T_first: np.ndarray, T_second: np.ndarray) -> float:
    return float(np.linalg.norm(T_second[:3, 3] - T_first[:3, 3]))


def scale_prior(key: int, T_first: np.ndarray, T_second: np.ndarray) -> gtsam.PriorFactorPose3:
    """Prior on the second frame that fixes the map's scale and (almost) nothing else.

    Its position is held tightly along the first-to-second baseline (sigma SCALE_SIGMA_ALONG x baseline) and
    loosely across it and in rotation, so the distance between the two frames is fixed while the direction
    of travel and the rotation stay the data's. PriorFactorPose3's translation error lives in the prior
    pose's body frame, hence the baseline is expressed there.
    """
    b = T_second[:3, 3] - T_first[:3, 3]
    length = float(np.linalg.norm(b))
    if length < MIN_SCALE_BASELINE:
        raise ValueError("scale prior needs two frames apart")
    d = T_second[:3, :3].T @ (b / length)
    along = (SCALE_SIGMA_ALONG * length) ** 2
    across = (SCALE_SIGMA_ACROSS * length) ** 2
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.eye(3) * SCALE_SIGMA_ROT**2
    cov[3:, 3:] = along * np.outer(d, d) + across * (np.eye(3) - np.outer(d, d))
    return gtsam.PriorFactorPose3(key, pose3(T_second), gtsam.noiseModel.Gaussian.Covariance(cov))


def landmark_prior(key: int, p_w: np.ndarray, depth: float, rel_sigma: float) -> gtsam.PriorFactorPoint3:
    """Weak prior at the landmark's initial point, sigma = rel_sigma x its depth in the host frame."""
    sigma = rel_sigma * max(float(depth), 1e-12)
    return gtsam.PriorFactorPoint3(key, gtsam.Point3(p_w), gtsam.noiseModel.Isotropic.Sigma(3, sigma))


def between_covariance(sigmas: object) -> np.ndarray:
    """(rot, trans), the 6 GTSAM-ordered sigmas [rx, ry, rz, tx, ty, tz], or a (6, 6) covariance in that
    order, as a (6, 6) covariance (ValueError for anything else)."""
    c = np.asarray(sigmas, dtype=np.float64)
    if c.shape == (6, 6):
        if not np.all(np.isfinite(c)) or not np.allclose(c, c.T) or np.linalg.eigvalsh(c).min() <= 0.0:
            raise ValueError("pose constraint covariance: expected a finite symmetric positive definite 6x6")
        return c
    s = c.ravel()
    if s.shape == (2,):
        s = pose_sigmas(float(s[0]), float(s[1]))
    if s.shape != (6,) or not np.all(np.isfinite(s)) or np.any(s <= 0.0):
        raise ValueError(f"pose constraint sigmas: expected 2 (rot, trans) or 6 positive values, got {s}")
    return np.diag(s ** 2)


def transform(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.atleast_2d(p) @ T[:3, :3].T + T[:3, 3]

