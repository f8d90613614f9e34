"""Trajectories: one type, TUM and KITTI files, and the bridge to evo.

A `Trajectory` is N timestamps (seconds) and N camera-to-world poses `T_wc` (4x4), as everywhere in this
project (see ARCHITECTURE.md, Conventions).

File formats (whitespace separated; commas are accepted as separators too; `#` starts a comment):
- TUM: ``t x y z qx qy qz qw`` per line. Quaternions are normalised on reading.
- KITTI: 12 values per line, the row-major 3x4 matrix ``[R | t]``. The file has no timestamps: they come from
  a separate times file (one value per line, as KITTI's ``times.txt``) or default to the frame index, in which
  case ``Trajectory.has_timestamps`` is False and evaluation associates poses by index.

Every reading error is a `TrajectoryError` that names the file and the line.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import numpy as np

from dinovo_slam.errors import TrajectoryError

if TYPE_CHECKING:  # evo is imported lazily: reading a file does not need it
    from evo.core.trajectory import PoseTrajectory3D

PathLike = str | os.PathLike

TUM_COLUMNS = 8
KITTI_COLUMNS = 12
FORMATS = ("auto", "tum", "kitti")

# Largest allowed |R^T R - I| entry of a rotation read from a file. KITTI ground truth is written with 7
# significant digits (deviations ~1e-6); a much larger deviation means a corrupt or misread file.
ROTATION_TOLERANCE = 1e-3
# Quaternions shorter than this cannot be normalised meaningfully.
MIN_QUATERNION_NORM = 1e-6


@dataclass
class Trajectory:
    """N poses with timestamps.

    timestamps: (N,) float64 seconds, strictly increasing.
    poses: (N, 4, 4) float64 camera-to-world transforms T_wc.
    has_timestamps: False when the timestamps are only frame indices (a KITTI file without a times file).
    source: where the trajectory came from (a file path), for messages.
    """

    timestamps: np.ndarray
    poses: np.ndarray
    has_timestamps: bool = True
    source: str = ""

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64)
        where = f"{self.source}: " if self.source else ""
        if self.poses.ndim != 3 or self.poses.shape[1:] != (4, 4):
            raise TrajectoryError(f"{where}poses must have shape (N, 4, 4), got {self.poses.shape}")
        if self.timestamps.shape[0] != self.poses.shape[0]:
            raise TrajectoryError(
                f"{where}{self.timestamps.shape[0]} timestamps for {self.poses.shape[0]} poses"
            )

    def __len__(self) -> int:
        return int(self.poses.shape[0])

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) camera centres in the world frame."""
        return self.poses[:, :3, 3]

    @property
    def rotations(self) -> np.ndarray:
        """(N, 3, 3) camera-to-world rotations."""
        return self.poses[:, :3, :3]

    @property
    def path_length(self) -> float:
        """Sum of the distances between consecutive positions, metres."""
        if len(self) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    def subset(self, indices: np.ndarray | list[int]) -> "Trajectory":
        idx = np.asarray(indices, dtype=np.int64)
        return Trajectory(self.timestamps[idx].copy(), self.poses[idx].copy(), self.has_timestamps, self.source)

    def quaternions_xyzw(self) -> np.ndarray:
        """(N, 4) unit quaternions (x, y, z, w) of the rotations, w >= 0."""
        from scipy.spatial.transform import Rotation

        q = Rotation.from_matrix(self.rotations).as_quat()  # scalar last
        q[q[:, 3] < 0] *= -1.0
        return q

    @staticmethod
    def from_tum_array(data: np.ndarray, source: str = "") -> "Trajectory":
        """From an (N, 8) array ``t x y z qx qy qz qw`` (quaternions are normalised)."""
        data = np.asarray(data, dtype=np.float64).reshape(-1, TUM_COLUMNS)
        q = data[:, 4:8] / np.linalg.norm(data[:, 4:8], axis=1, keepdims=True)
        poses = np.tile(np.eye(4), (data.shape[0], 1, 1))
        poses[:, :3, :3] = _quat_xyzw_to_matrix(q)
        poses[:, :3, 3] = data[:, 1:4]
        return Trajectory(data[:, 0].copy(), poses, True, source)

    # --- evo -------------------------------------------------------------------------------------
    def to_evo(self) -> "PoseTrajectory3D":
        """An evo PoseTrajectory3D with the same timestamps and poses (copies)."""
        from evo.core.trajectory import PoseTrajectory3D

        return PoseTrajectory3D(
            poses_se3=[p.copy() for p in self.poses],
            timestamps=self.timestamps.copy(),
            meta={"name": self.source} if self.source else None,
        )

    @staticmethod
    def from_evo(traj: "PoseTrajectory3D", has_timestamps: bool = True, source: str = "") -> "Trajectory":
        """From an evo PoseTrajectory3D (or PosePath3D, which gets index timestamps)."""
        poses = np.stack([np.asarray(p, dtype=np.float64) for p in traj.poses_se3]) if traj.num_poses else np.zeros((0, 4, 4))
        stamps = getattr(traj, "timestamps", None)
        if stamps is None:
            stamps = np.arange(len(poses), dtype=np.float64)
            has_timestamps = False
        return Trajectory(np.asarray(stamps, dtype=np.float64).copy(), poses, has_timestamps, source)


def to_evo(traj: Trajectory) -> "PoseTrajectory3D":
    """Module-level alias of `Trajectory.to_evo`."""
    return traj.to_evo()


def from_evo(traj: "PoseTrajectory3D", has_timestamps: bool = True, source: str = "") -> Trajectory:
    """Module-level alias of `Trajectory.from_evo`."""
    return Trajectory.from_evo(traj, has_timestamps=has_timestamps, source=source)


# --- reading -------------------------------------------------------------------------------------


def read_trajectory(
    path: PathLike,
    fmt: str = "auto",
    times: PathLike | None = None,
    *,
    rotation_tol: float = ROTATION_TOLERANCE,
) -> Trajectory:
    """Read a TUM or KITTI trajectory file.

    fmt: "auto" (8 columns -> TUM, 12 -> KITTI, judged on the first data line), "tum" or "kitti".
    times: for KITTI files, a file with one timestamp per line; without it the timestamps are the frame
    indices 0, 1, 2, ... and the result has ``has_timestamps=False``. Not allowed with TUM files.
    rotation_tol: largest allowed |R^T R - I| entry of a KITTI rotation; accepted rotations are projected
    onto SO(3).
    """
    if fmt not in FORMATS:
        raise TrajectoryError(f"{path}: unknown trajectory format {fmt!r}; expected one of {', '.join(FORMATS)}")
    rows = list(_data_rows(path))
    if not rows:
        raise TrajectoryError(f"{path}: empty trajectory file (no pose lines)")
    if fmt == "auto":
        lineno, first = rows[0]
        if len(first) == TUM_COLUMNS:
            fmt = "tum"
        elif len(first) == KITTI_COLUMNS:
            fmt = "kitti"
        else:
            raise TrajectoryError(
                f"{path}:{lineno}: cannot detect the format from {len(first)} values; expected "
                f"{TUM_COLUMNS} (TUM: t x y z qx qy qz qw) or {KITTI_COLUMNS} (KITTI: row-major 3x4)"
            )
    if fmt == "tum":
        if times is not None:
            raise TrajectoryError(f"{path}: TUM files carry their own timestamps; a times file ({times}) is not allowed")
        return _parse_tum(path, rows)
    return _parse_kitti(path, rows, times, rotation_tol)


def read_tum(path: PathLike) -> Trajectory:
    return read_trajectory(path, "tum")


def read_kitti(path: PathLike, times: PathLike | None = None, *, rotation_tol: float = ROTATION_TOLERANCE) -> Trajectory:
    return read_trajectory(path, "kitti", times, rotation_tol=rotation_tol)


def read_times(path: PathLike) -> np.ndarray:
    """A times file: one timestamp (seconds) per line, strictly increasing."""
    rows = list(_data_rows(path))
    if not rows:
        raise TrajectoryError(f"{path}: empty times file (no timestamp lines)")
    values = _numeric_matrix(path, rows, 1, "times file: one timestamp per line")
    stamps = values[:, 0]
    _check_increasing(path, rows, stamps)
    return stamps


def _data_rows(path: PathLike) -> Iterator[tuple[int, list[str]]]:
    """(1-based line number, fields) of every non-blank, non-comment line."""
    try:
        with open(path, "r", encoding="utf-8", errors="replace") as f:
            for lineno, line in enumerate(f, start=1):
                line = line.split("#", 1)[0].replace(",", " ").strip()
                if line:
                    yield lineno, line.split()
    except FileNotFoundError:
        raise TrajectoryError(f"{path}: trajectory file not found") from None
    except IsADirectoryError:
        raise TrajectoryError(f"{path}: is a directory, not a trajectory file") from None
    except OSError as exc:
        raise TrajectoryError(f"{path}: cannot read ({exc.strerror or exc})") from None


def _numeric_matrix(path: PathLike, rows: list[tuple[int, list[str]]], columns: int, what: str) -> np.ndarray:
    out = np.empty((len(rows), columns), dtype=np.float64)
    for i, (lineno, fields) in enumerate(rows):
        if len(fields) != columns:
            raise TrajectoryError(f"{path}:{lineno}: expected {columns} values ({what}), found {len(fields)}")
        for j, text in enumerate(fields):
            try:
                value = float(text)
            except ValueError:
                raise TrajectoryError(f"{path}:{lineno}: value {j + 1} is not a number: {text!r}") from None
            if not math.isfinite(value):
                raise TrajectoryError(f"{path}:{lineno}: value {j + 1} is not finite: {text!r}")
            out[i, j] = value
    return out


def _check_increasing(path: PathLike, rows: list[tuple[int, list[str]]], stamps: np.ndarray) -> None:
    bad = np.nonzero(np.diff(stamps) <= 0.0)[0]
    if bad.size:
        k = int(bad[0]) + 1
        raise TrajectoryError(
            f"{path}:{rows[k][0]}: timestamps must be strictly increasing; {stamps[k]!r} follows "
            f"{stamps[k - 1]!r} (line {rows[k - 1][0]})"
        )


def _parse_tum(path: PathLike, rows: list[tuple[int, list[str]]]) -> Trajectory:
    data = _numeric_matrix(path, rows, TUM_COLUMNS, "TUM: t x y z qx qy qz qw")
    norms = np.linalg.norm(data[:, 4:8], axis=1)
    bad = np.nonzero(norms < MIN_QUATERNION_NORM)[0]
    if bad.size:
        raise TrajectoryError(
            f"{path}:{rows[int(bad[0])][0]}: quaternion (qx qy qz qw) has norm {norms[bad[0]]:.3g}, "
            "not a rotation"
        )
    _check_increasing(path, rows, data[:, 0])
    return Trajectory.from_tum_array(data, source=str(path))


def _parse_kitti(
    path: PathLike, rows: list[tuple[int, list[str]]], times: PathLike | None, rotation_tol: float
) -> Trajectory:
    data = _numeric_matrix(path, rows, KITTI_COLUMNS, "KITTI: row-major 3x4 matrix")
    n = data.shape[0]
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :] = data.reshape(n, 3, 4)
    rot = poses[:, :3, :3]
    dev = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rot)
    bad = np.nonzero((dev > rotation_tol) | (det <= 0.0))[0]
    if bad.size:
        k = int(bad[0])
        raise TrajectoryError(
            f"{path}:{rows[k][0]}: rotation is not orthonormal (max |R^T R - I| = {dev[k]:.3g}, "
            f"det = {det[k]:.6g}; tolerance {rotation_tol:g})"
        )
    poses[:, :3, :3] = _project_to_so3(rot)
    if times is None:
        return Trajectory(np.arange(n, dtype=np.float64), poses, has_timestamps=False, source=str(path))
    stamps = read_times(times)
    if stamps.shape[0] != n:
        raise TrajectoryError(
            f"{times}: {stamps.shape[0]} timestamps for the {n} poses of {path}"
        )
    return Trajectory(stamps, poses, has_timestamps=True, source=str(path))


def _project_to_so3(rot: np.ndarray) -> np.ndarray:
    """Nearest rotation matrices (Frobenius norm) of nearly orthonormal (N, 3, 3) matrices."""
    u, _, vt = np.linalg.svd(rot)
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, 2] *= d[:, None]
    return u @ vt


def _quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - z * w)
    r[:, 0, 2] = 2 * (x * z + y * w)
    r[:, 1, 0] = 2 * (x * y + z * w)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - x * w)
    r[:, 2, 0] = 2 * (x * z - y * w)
    r[:, 2, 1] = 2 * (y * z + x * w)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


# --- writing -------------------------------------------------------------------------------------


def _fmt(x: float) -> str:
    """Shortest text that reads back as exactly the same float64."""
    return repr(float(x))


def write_tum(path: PathLike, traj: Trajectory) -> Path:
    """Write ``t x y z qx qy qz qw`` lines (exact float64 round trip). Returns the path."""
    path = Path(path)
    q = traj.quaternions_xyzw()
    lines = ["# timestamp tx ty tz qx qy qz qw (T_wc, camera-to-world)\n"]
    for t, p, qi in zip(traj.timestamps, traj.positions, q):
        lines.append(" ".join(_fmt(v) for v in (t, *p, *qi)) + "\n")
    path.write_text("".join(lines), encoding="utf-8")
    return path


def write_kitti(path: PathLike, traj: Trajectory) -> Path:
    """Write 12 values per line (row-major 3x4 T_wc, exact float64 round trip). Returns the path.

    KITTI files have no timestamps; write them separately with `write_times` if they matter.
    """
    path = Path(path)
    lines = [" ".join(_fmt(v) for v in pose[:3, :].reshape(-1)) + "\n" for pose in traj.poses]
    path.write_text("".join(lines), encoding="utf-8")
    return path


def write_times(path: PathLike, traj: Trajectory) -> Path:
    """Write one timestamp per line (the partner of a KITTI file). Returns the path."""
    path = Path(path)
    path.write_text("".join(_fmt(t) + "\n" for t in traj.timestamps), encoding="utf-8")
    return path
