"""KITTI odometry: `sequences/XX/image_0|image_2/*.png`, calib.txt (P0..P3), times.txt, `poses/XX.txt`.

Also reads an optional `sequences/XX/depth/<frame>.png` (16-bit, metres = value / 256, 0 = invalid),
the layout the synthetic worlds write. A depth file missing for some frame gives `Frame.depth = None`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import DataConfig
from ..errors import DatasetError
from ..types import Intrinsics
from .base import GroundTruth, Sequence
from .calib import Calibration
from .image_io import read_depth_png, read_image
from .poses import read_kitti_poses
from .registry import register_reader
from .textio import natural_key, parse_float, read_rows, read_times

CAMERAS = ("image_0", "image_2", "image_1", "image_3")
KITTI_DEPTH_SCALE = 256.0


def _is_sequence_dir(p: Path) -> bool:
    return p.is_dir() and (p / "calib.txt").is_file() and any((p / c).is_dir() for c in ("image_0", "image_2"))


def find_sequence_dir(path: Path) -> Path | None:
    """The sequence folder itself, or the only sequence of a root holding `sequences/` (or of `sequences/`)."""
    if _is_sequence_dir(path):
        return path
    for seqs in (path / "sequences", path):
        if seqs.is_dir():
            found = sorted(p for p in seqs.iterdir() if _is_sequence_dir(p))
            if len(found) == 1:
                return found[0]
            if len(found) > 1:
                names = ", ".join(p.name for p in found)
                raise DatasetError(f"{path} holds several KITTI sequences ({names}); pass one of them, "
                                   f"e.g. {found[0]}")
    return None


def read_kitti_calib(path: Path, camera: str) -> Calibration:
    """Intrinsics from the `P<n>:` line of calib.txt that belongs to `image_<n>`."""
    key = "P" + camera.split("_")[-1] + ":"
    for lineno, fields in read_rows(path, what="calibration file"):
        if fields[0] == key:
            if len(fields) < 13:
                raise DatasetError(f"{path}:{lineno}: {key} needs 12 numbers")
            P = np.array([parse_float(x, path, lineno, "calibration value") for x in fields[1:13]]).reshape(3, 4)
            return Calibration(Intrinsics(float(P[0, 0]), float(P[1, 1]), float(P[0, 2]), float(P[1, 2])))
    raise DatasetError(f"{path}: no '{key}' line (needed for {camera})")


@register_reader("kitti")
class KittiSequence(Sequence):
    """One KITTI odometry sequence; ground truth matched by frame index."""

    looks_for = "KITTI: sequences/XX with image_0|image_2 and calib.txt (the XX folder, or a root with one sequence)"

    @classmethod
    def detect(cls, path: Path) -> bool:
        return find_sequence_dir(path) is not None

    def __init__(self, path: str | Path, cfg: DataConfig) -> None:
        path = Path(path)
        if not path.is_dir():
            raise DatasetError(f"KITTI sequence folder not found: {path}")
        seq = find_sequence_dir(path)
        if seq is None:
            raise DatasetError(f"{path}: no KITTI sequence (needs image_0 or image_2 and calib.txt)")
        super().__init__(seq, cfg)
        camera = cfg.camera
        if camera == "auto":
            camera = "image_0" if (seq / "image_0").is_dir() else "image_2"
        if camera not in CAMERAS:
            raise DatasetError(f"data.camera={camera!r} is not a KITTI camera (auto, {', '.join(CAMERAS)})")
        self.image_dir = seq / camera
        if not self.image_dir.is_dir():
            raise DatasetError(f"KITTI image folder not found: {self.image_dir}")
        self.depth_dir = seq / "depth"
        calib = None if cfg.calib else read_kitti_calib(seq / "calib.txt", camera)
        times_file = seq / "times.txt"
        if times_file.is_file():  # one line per frame: names follow the official numbering
            times = np.asarray(read_times(times_file))
            names = [f"{i:06d}.png" for i in range(len(times))]
        else:
            names = sorted((p.name for p in self.image_dir.glob("*.png")), key=natural_key)
            times = np.arange(len(names), dtype=np.float64)
        self._setup(names, times, calib)

    def _source(self, k: int) -> str:
        return str(self.image_dir / self._raw_names[k])

    def _read_raw(self, k: int) -> np.ndarray:
        return read_image(self.image_dir / self._raw_names[k])

    def _read_depth(self, k: int) -> np.ndarray | None:
        f = self.depth_dir / self._raw_names[k]
        return read_depth_png(f, KITTI_DEPTH_SCALE) if f.is_file() else None

    def _dataset_gt(self) -> GroundTruth | None:
        root = self.path.parent.parent if self.path.parent.name == "sequences" else self.path.parent
        f = root / "poses" / f"{self.path.name}.txt"
        return (None, read_kitti_poses(f), f) if f.is_file() else None
