"""The relative pose of two keyframes from one's map points seen in the other (PnP), with its covariance.

Used by proximity loop closure with `loop.proximity_constraint: pose`: a revisit becomes one pose-to-pose
factor instead of hundreds of new observations of old landmarks, which is the pattern iSAM2 pays most for
(such landmarks join the cliques from the old frame up to the root). Measured on the 600 + 100 frame
revisit: map worker 3.9 GB against 13.4 GB (benchmarks/RESULTS.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dinovo_slam.types import Intrinsics

RANSAC_PX = 2.0  # PnP RANSAC inlier threshold at 640 px image width (scaled with the width)
MIN_INLIERS = 12
SIGMA_FLOOR_PX = 0.5  # the pixel noise assumed is the inliers' robust residual spread, at least this
SIGMA_INFLATION = 2.0  # LK errors of neighbouring patches are correlated: the covariance of independent
#                        pixels is too confident by about this factor in sigma
JACOBIAN_STEP = 1e-6
# floors of the covariance (added in quadrature): PnP on many points gives sigmas of micro-radians along some
# axes, and such a factor makes iSAM2's linear systems too poorly conditioned to solve (measured on the city
# tour: IndeterminantLinearSystem in every batch after the first proximity round)
ROT_SIGMA_FLOOR = 1e-3  # rad
TRANS_SIGMA_FLOOR = 2e-3  # of the median depth of the points


@dataclass
class RelativePose:
    T_ij: np.ndarray  # (4, 4): T_wi^-1 T_wj, as GTSAM's BetweenFactorPose3(X(i), X(j)) measures it
    covariance: np.ndarray  # (6, 6) in GTSAM's Pose3 tangent order [rotation, translation], right-perturbed
    inliers: int
    residual_px: float  # median reprojection error of the inliers


def _project(K: np.ndarray, T_ji: np.ndarray, P_i: np.ndarray) -> np.ndarray:
    Q = P_i @ T_ji[:3, :3].T + T_ji[:3, 3]
    return np.c_[K[0, 0] * Q[:, 0] / Q[:, 2] + K[0, 2], K[1, 1] * Q[:, 1] / Q[:, 2] + K[1, 2]]


def _perturbed(T: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """T * Exp(xi), xi = [rotation, translation] (first order in the translation: enough for a Jacobian)."""
    D = np.eye(4)
    D[:3, :3] = cv2.Rodrigues(xi[:3].reshape(3, 1))[0]
    D[:3, 3] = xi[3:]
    return T @ D


def _covariance(K: np.ndarray, T_ij: np.ndarray, P_i: np.ndarray, sigma_px: float) -> np.ndarray:
    """sigma^2 (J^T J)^-1 of the reprojection residuals with respect to a right perturbation of T_ij."""
    base = _project(K, np.linalg.inv(T_ij), P_i).ravel()
    J = np.empty((base.size, 6))
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = JACOBIAN_STEP
        J[:, k] = (_project(K, np.linalg.inv(_perturbed(T_ij, xi)), P_i).ravel() - base) / JACOBIAN_STEP
    return (sigma_px * SIGMA_INFLATION) ** 2 * np.linalg.inv(J.T @ J)


def relative_pose(points_i: np.ndarray, pixels_j: np.ndarray, intrinsics: Intrinsics, guess_T_ij: np.ndarray,
                  image_width: int) -> RelativePose | None:
    """T_ij from `points_i` (N, 3; frame i's camera coordinates) observed at `pixels_j` (N, 2) in frame j.

    PnP RANSAC from the map's guess, Levenberg-Marquardt on the inliers, covariance from the inliers'
    Jacobian. None when too few inliers agree (the revisit is not confirmed by the geometry)."""
    K = intrinsics.matrix()
    front = points_i[:, 2] > 0
    if front.sum() < MIN_INLIERS:
        return None
    P, uv = np.ascontiguousarray(points_i[front], np.float64), np.ascontiguousarray(pixels_j[front], np.float64)
    T_ji = np.linalg.inv(guess_T_ij)
    rvec = cv2.Rodrigues(T_ji[:3, :3])[0]
    tvec = T_ji[:3, 3].reshape(3, 1).copy()
    thresh = RANSAC_PX * image_width / 640.0
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(P, uv, K, None, rvec=rvec, tvec=tvec, useExtrinsicGuess=True,
                                                 iterationsCount=200, reprojectionError=thresh, confidence=0.999)
        if not ok or inl is None or len(inl) < MIN_INLIERS:
            return None
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(P[inl], uv[inl], K, None, rvec, tvec)
    except cv2.error:
        return None
    T_ji = np.eye(4)
    T_ji[:3, :3], T_ji[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    res = np.linalg.norm(_project(K, T_ji, P[inl]) - uv[inl], axis=1)
    inl = inl[res <= thresh]  # the refined pose's inliers
    if inl.size < MIN_INLIERS:
        return None
    res = np.linalg.norm(_project(K, T_ji, P[inl]) - uv[inl], axis=1)
    sigma = max(SIGMA_FLOOR_PX * image_width / 640.0, 1.4826 * float(np.median(res)))
    T_ij = np.linalg.inv(T_ji)
    cov = _covariance(K, T_ij, P[inl], sigma)
    if not np.all(np.isfinite(cov)):
        return None
    t_floor = TRANS_SIGMA_FLOOR * float(np.median(P[inl, 2]))
    cov = cov + np.diag([ROT_SIGMA_FLOOR ** 2] * 3 + [t_floor ** 2] * 3)
    return RelativePose(T_ij, 0.5 * (cov + cov.T), int(inl.size), float(np.median(res)))
