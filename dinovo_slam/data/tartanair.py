"""TartanAir: `image_left/*.png`, `pose_left.txt` (`tx ty tz qx qy qz qw`, NED), optional `depth_left/*.npy`.

Poses are converted from NED (x forward, y right, z down) to the camera convention (x right, y down,
z forward) as DPVO/DROID do: T_cam = P T_ned P^-1 with P the axis permutation [1, 2, 0]
(cam x = ned y, cam y = ned z, cam z = ned x). Intrinsics 320 320 320 240; timestamps = frame index.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import DataConfig
from ..errors import DatasetError
from ..types import Intrinsics
from .base import GroundTruth, Sequence
from .calib import Calibration
from .image_io import read_image
from .poses import pose_from_tq
from .registry import register_reader
from .textio import natural_key, parse_float, read_rows

TARTANAIR_CALIB = Calibration(Intrinsics(320.0, 320.0, 320.0, 240.0), size=(640, 480))
NED_TO_CAM = np.eye(4)[[1, 2, 0, 3]]  # rows pick ned axes y, z, x -> cam x, y, z


def ned_to_cam(T_ned: np.ndarray) -> np.ndarray:
    """Conjugate NED poses (...,4,4) into the camera axis convention."""
    return NED_TO_CAM @ T_ned @ NED_TO_CAM.T


def read_tartanair_poses(path: Path) -> np.ndarray:
    """pose_left.txt -> camera-convention T_wc (N,4,4)."""
    poses = []
    for n, f in read_rows(path, min_cols=7, what="TartanAir pose file"):
        v = [parse_float(x, path, n, "pose value") for x in f[:7]]
        try:
            poses.append(pose_from_tq(np.array(v[:3]), np.array(v[3:7])))
        except ValueError:
            raise DatasetError(f"{path}:{n}: invalid quaternion {v[3:7]}") from None
    return ned_to_cam(np.asarray(poses).reshape(-1, 4, 4))


@register_reader("tartanair")
class TartanAirSequence(Sequence):
    """One TartanAir trajectory (left camera)."""

    looks_for = "TartanAir: a folder with image_left/ and pose_left.txt"

    @classmethod
    def detect(cls, path: Path) -> bool:
        return (path / "image_left").is_dir() and (path / "pose_left.txt").is_file()

    def __init__(self, path: str | Path, cfg: DataConfig) -> None:
        path = Path(path)
        self.image_dir = path / "image_left"
        if not self.image_dir.is_dir():
            raise DatasetError(f"TartanAir image folder not found: {self.image_dir}")
        super().__init__(path, cfg)
        self.depth_dir = path / "depth_left"
        names = sorted((p.name for p in self.image_dir.glob("*.png")), key=natural_key)
        self._setup(names, np.arange(len(names), dtype=np.float64), TARTANAIR_CALIB)

    def _source(self, k: int) -> str:
        return str(self.image_dir / self._raw_names[k])

    def _read_raw(self, k: int) -> np.ndarray:
        return read_image(self.image_dir / self._raw_names[k])

    def _read_depth(self, k: int) -> np.ndarray | None:
        f = self.depth_dir / (Path(self._raw_names[k]).stem + "_depth.npy")
        if not f.is_file():
            return None
        try:
            return np.load(f).astype(np.float32)
        except (OSError, ValueError) as exc:
            raise DatasetError(f"cannot read depth {f}: {exc}") from exc

    def _dataset_gt(self) -> GroundTruth | None:
        f = self.path / "pose_left.txt"
        return (None, read_tartanair_poses(f), f) if f.is_file() else None
