"""TUM RGB-D: rgb.txt (`timestamp filename`), groundtruth.txt (`t tx ty tz qx qy qz qw`).

Intrinsics come from the dataset name (freiburg1/2/3 in the folder name, `data.tum_camera` to force,
fr1 by default), with the published distortion of fr1 and fr2.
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
from .poses import read_tum_trajectory
from .registry import register_reader
from .textio import parse_float, read_rows

TUM_CAMERAS: dict[str, Calibration] = {
    "fr1": Calibration(Intrinsics(517.3, 516.5, 318.6, 255.3), np.array([0.2624, -0.9531, -0.0054, 0.0026, 1.1633])),
    "fr2": Calibration(Intrinsics(520.9, 521.0, 325.1, 249.7), np.array([0.2312, -0.7849, -0.0033, -0.0001, 0.9172])),
    "fr3": Calibration(Intrinsics(535.4, 539.2, 320.1, 247.6)),
}


def tum_camera_of(path: Path, choice: str = "auto") -> str:
    """fr1/fr2/fr3 from `choice`, else from 'freiburgN' in the folder name, else fr1."""
    if choice != "auto":
        return choice
    name = path.resolve().name.lower()
    for n in ("1", "2", "3"):
        if f"freiburg{n}" in name or f"fr{n}_" in name:
            return f"fr{n}"
    return "fr1"


@register_reader("tum")
class TumSequence(Sequence):
    """A TUM RGB-D sequence (colour images only)."""

    looks_for = "TUM RGB-D: a folder with rgb.txt"

    @classmethod
    def detect(cls, path: Path) -> bool:
        return path.is_dir() and (path / "rgb.txt").is_file()

    def __init__(self, path: str | Path, cfg: DataConfig) -> None:
        path = Path(path)
        if not path.is_dir():
            raise DatasetError(f"TUM sequence folder not found: {path}")
        super().__init__(path, cfg)
        self.camera = tum_camera_of(path, cfg.tum_camera)
        index = path / "rgb.txt"
        names, times = [], []
        for lineno, fields in read_rows(index, min_cols=2, what="TUM image list"):
            times.append(parse_float(fields[0], index, lineno, "timestamp"))
            names.append(fields[1])
        self._setup(names, np.asarray(times), TUM_CAMERAS[self.camera])

    def _read_raw(self, k: int) -> np.ndarray:
        return read_image(self.path / self._raw_names[k])

    def _dataset_gt(self) -> GroundTruth | None:
        f = self.path / "groundtruth.txt"
        return (*read_tum_trajectory(f), f) if f.is_file() else None
