"""Small numpy geometry for the frontend's bookkeeping (guesses, motion model, interpolation)."""
from __future__ import annotations

import cv2
import numpy as np


def inv_pose(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def project_patches(pose_host_cw: np.ndarray, pose_target_cw: np.ndarray, xy: np.ndarray, invd: np.ndarray,
                    K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (M,2) and depths (M,) of host-frame patches (pixel xy, inverse depth) seen from the target."""
    fx, fy, cx, cy = K
    P = np.stack([(xy[:, 0] - cx) / fx, (xy[:, 1] - cy) / fy, np.ones(len(xy)), invd], axis=1)
    T = pose_target_cw @ inv_pose(pose_host_cw)
    X = P @ T.T  # homogeneous: (x, y, z, d)
    z = X[:, 2]
    safe = np.where(np.abs(z) < 1e-9, 1e-9, z)
    uv = np.stack([fx * X[:, 0] / safe + cx, fy * X[:, 1] / safe + cy], axis=1)
    return uv, z / np.maximum(invd, 1e-12)


def se3_log_np(T: np.ndarray) -> np.ndarray:
    """(rotation vector, translation) as 6 numbers: a simple chart, enough for damped extrapolation."""
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    return np.concatenate([rvec.reshape(3), T[:3, 3]])


def se3_exp_np(v: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(v[:3].reshape(3, 1))[0]
    T[:3, 3] = v[3:]
    return T


def damped_linear_motion(prev_cw: np.ndarray, prev2_cw: np.ndarray, damping: float) -> np.ndarray:
    """DPVO's motion model: apply `damping` times the last relative motion again."""
    delta = prev_cw @ inv_pose(prev2_cw)
    return se3_exp_np(damping * se3_log_np(delta)) @ prev_cw

