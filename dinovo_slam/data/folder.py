"""A folder of images (png/jpg, natural name order) with `calib.txt` (`fx fy cx cy [k1 k2 p1 p2 [k3]]`)
or `data.calib`; optional `times.txt` (one time a line; else index / data.fps) and optional
`groundtruth.txt` (TUM format)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import DataConfig
from ..errors import DatasetError
from .base import GroundTruth, Sequence
from .calib import load_calib
from .image_io import read_image
from .poses import read_tum_trajectory
from .registry import register_reader
from .textio import natural_key, read_times

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


def list_images(folder: Path) -> list[str]:
    return sorted((p.name for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()),
                  key=natural_key)


@register_reader("folder")
class FolderSequence(Sequence):
    """Images in one folder, your own calibration."""

    looks_for = "image folder: png/jpg images with calib.txt beside them"

    @classmethod
    def detect(cls, path: Path) -> bool:
        return path.is_dir() and (path / "calib.txt").is_file() and bool(list_images(path))

    def __init__(self, path: str | Path, cfg: DataConfig) -> None:
        path = Path(path)
        if not path.is_dir():
            raise DatasetError(f"image folder not found: {path}")
        super().__init__(path, cfg)
        names = list_images(path)
        if not names:
            raise DatasetError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) in {path}")
        times_file = path / "times.txt"
        if times_file.is_file():
            times = np.asarray(read_times(times_file))
            if len(times) != len(names):
                raise DatasetError(f"{times_file} has {len(times)} timestamps for {len(names)} images in {path}")
        else:
            times = np.arange(len(names), dtype=np.float64) / cfg.fps
        calib_file = path / "calib.txt"
        if not cfg.calib and not calib_file.is_file():
            raise DatasetError(f"calibration not found: {calib_file} (or give data.calib=FILE)")
        self._setup(names, times, None if cfg.calib else load_calib(calib_file))

    def _read_raw(self, k: int) -> np.ndarray:
        return read_image(self.path / self._raw_names[k])

    def _dataset_gt(self) -> GroundTruth | None:
        f = self.path / "groundtruth.txt"
        return (*read_tum_trajectory(f), f) if f.is_file() else None
