"""EuRoC MAV: `mav0/cam0/data.csv` + `data/<ns>.png`, `sensor.yaml` (intrinsics, radial-tangential, T_BS).

Ground truth, first found of: `data.gt` (camera frame: TUM file or EuRoC csv), `leftcam_groundtruth.csv`
next to `mav0` (camera frame), the official `mav0/state_groundtruth_estimate0/data.csv` (IMU body
frame, converted with the camera's T_BS: T_wc = T_wb @ T_BS). Timestamps are ns * 1e-9 s.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import DataConfig
from ..errors import DatasetError
from .base import GroundTruth, Sequence
from .calib import Calibration, load_calib, read_opencv_yaml
from .image_io import read_image
from .poses import read_euroc_trajectory
from .registry import register_reader
from .textio import parse_ns, read_rows


def find_mav0(path: Path) -> Path | None:
    """`mav0` itself or a folder holding it."""
    for p in (path, path / "mav0"):
        if p.is_dir() and p.name == "mav0" and any(p.glob("cam*/data.csv")):
            return p
    return None


def read_T_BS(sensor_yaml: Path) -> np.ndarray:
    """The camera-to-body extrinsics of a EuRoC sensor.yaml as 4x4."""
    d = read_opencv_yaml(sensor_yaml)
    try:
        return np.asarray(d["T_BS"]["data"], np.float64).reshape(4, 4)
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"{sensor_yaml}: no valid T_BS (4x4) entry ({exc})") from None


@register_reader("euroc")
class EurocSequence(Sequence):
    """One EuRoC camera (cam0 by default; data.camera=cam1 for the right one)."""

    looks_for = "EuRoC: mav0/cam0/data.csv (the mav0 folder or its parent)"

    @classmethod
    def detect(cls, path: Path) -> bool:
        return find_mav0(path) is not None

    def __init__(self, path: str | Path, cfg: DataConfig) -> None:
        path = Path(path)
        mav0 = find_mav0(path)
        if mav0 is None:
            raise DatasetError(f"EuRoC folder not found: {path} (expected mav0/cam0/data.csv in it)")
        super().__init__(mav0.parent, cfg)
        self.mav0 = mav0
        cam = "cam0" if cfg.camera == "auto" else cfg.camera
        self.camera = cam
        self.cam_dir = mav0 / cam
        self.sensor_yaml = self.cam_dir / "sensor.yaml"
        index = self.cam_dir / "data.csv"
        if not index.is_file():
            raise DatasetError(f"EuRoC camera list not found: {index} (data.camera={cfg.camera!r})")
        names, ns = [], []
        for lineno, fields in read_rows(index, sep=",", min_cols=2, what="EuRoC image list"):
            ns.append(parse_ns(fields[0], index, lineno))
            names.append(fields[1])
        calib: Calibration | None = None
        if not cfg.calib:
            if not self.sensor_yaml.is_file():
                raise DatasetError(f"EuRoC calibration not found: {self.sensor_yaml}")
            calib = load_calib(self.sensor_yaml)
        self._setup(names, np.asarray(ns, np.int64) * 1e-9, calib)

    def _source(self, k: int) -> str:
        return str(self.cam_dir / "data" / self._raw_names[k])

    def _read_raw(self, k: int) -> np.ndarray:
        return read_image(self.cam_dir / "data" / self._raw_names[k])

    def _dataset_gt(self) -> GroundTruth | None:
        cam_gt = self.mav0.parent / "leftcam_groundtruth.csv"
        if cam_gt.is_file() and self.camera == "cam0":  # it is the left (cam0) camera's trajectory
            return (*read_euroc_trajectory(cam_gt), cam_gt)
        body_gt = self.mav0 / "state_groundtruth_estimate0" / "data.csv"
        if body_gt.is_file():
            times, T_wb = read_euroc_trajectory(body_gt)
            return times, T_wb @ read_T_BS(self.sensor_yaml), body_gt
        return None
