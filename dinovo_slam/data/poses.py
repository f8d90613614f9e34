"""Ground-truth helpers: quaternions, trajectory files (TUM, EuRoC csv, KITTI) and timestamp association."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError
from .textio import parse_float, parse_ns, read_rows

GT_TOLERANCE_S = 0.01  # max |t_frame - t_gt| for a ground-truth pose to belong to a frame


def quat_to_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """3x3 rotation of a (not necessarily unit) quaternion given as x, y, z, w."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError("zero or non-finite quaternion")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def pose_from_tq(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """4x4 T from a translation and an x, y, z, w quaternion."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(*q_xyzw)
    T[:3, 3] = t
    return T


def _pose_row(vals: list[float], path: Path, lineno: int, q_order: str) -> np.ndarray:
    t = np.array(vals[0:3])
    q = np.array(vals[3:7])
    if q_order == "wxyz":
        q = q[[1, 2, 3, 0]]
    try:
        return pose_from_tq(t, q)
    except ValueError:
        raise DatasetError(f"{path}:{lineno}: invalid quaternion {vals[3:7]}") from None


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM format `t tx ty tz qx qy qz qw` -> (times (N,), T_wc (N,4,4))."""
    times, poses = [], []
    for n, f in read_rows(path, min_cols=8, what="ground-truth file"):
        vals = [parse_float(x, path, n) for x in f[:8]]
        times.append(vals[0])
        poses.append(_pose_row(vals[1:], path, n, "xyzw"))
    return np.asarray(times, np.float64), np.asarray(poses).reshape(-1, 4, 4)


def read_euroc_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """EuRoC csv `timestamp[ns], px, py, pz, qw, qx, qy, qz[, ...]` -> (times in s, T (N,4,4))."""
    times, poses = [], []
    for n, f in read_rows(path, sep=",", min_cols=8, what="ground-truth file"):
        times.append(parse_ns(f[0], path, n) * 1e-9)
        vals = [parse_float(x, path, n) for x in f[1:8]]
        poses.append(_pose_row(vals, path, n, "wxyz"))
    return np.asarray(times, np.float64), np.asarray(poses).reshape(-1, 4, 4)


def read_kitti_poses(path: Path) -> np.ndarray:
    """KITTI poses: 12 values a line, row-major 3x4 T_wc -> (N,4,4)."""
    poses = []
    for n, f in read_rows(path, min_cols=12, what="poses file"):
        T = np.eye(4)
        T[:3, :] = np.array([parse_float(x, path, n, "pose value") for x in f[:12]]).reshape(3, 4)
        poses.append(T)
    return np.asarray(poses).reshape(-1, 4, 4)


def read_trajectory(path: str | Path) -> tuple[np.ndarray | None, np.ndarray]:
    """Any supported ground-truth file, told apart by its first data line.

    Comma-separated -> EuRoC csv (ns); 8 whitespace fields -> TUM; 12 -> KITTI (times None: match by index).
    """
    path = Path(path)
    rows = read_rows(path, what="ground-truth file")
    if not rows:
        raise DatasetError(f"ground-truth file {path} has no poses")
    first = rows[0][1]
    if "," in " ".join(first):
        return read_euroc_trajectory(path)
    if len(first) == 12:
        return None, read_kitti_poses(path)
    if len(first) >= 8:
        return read_tum_trajectory(path)
    raise DatasetError(f"{path}:{rows[0][0]}: not a TUM (8 values), KITTI (12) or EuRoC csv ground-truth line")


def associate(frame_times: np.ndarray, gt_times: np.ndarray, tol: float = GT_TOLERANCE_S) -> np.ndarray:
    """For each frame time, the index of the nearest ground-truth time within `tol`, else -1."""
    out = np.full(len(frame_times), -1, dtype=np.int64)
    if len(gt_times) == 0 or len(frame_times) == 0:
        return out
    order = np.argsort(gt_times, kind="stable")
    g = gt_times[order]
    pos = np.searchsorted(g, frame_times)
    lo = np.clip(pos - 1, 0, len(g) - 1)
    hi = np.clip(pos, 0, len(g) - 1)
    pick = np.where(np.abs(g[lo] - frame_times) <= np.abs(g[hi] - frame_times), lo, hi)
    ok = np.abs(g[pick] - frame_times) <= tol
    out[ok] = order[pick[ok]]
    return out
