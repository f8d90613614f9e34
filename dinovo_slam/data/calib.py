"""Camera calibration of a source: pinhole intrinsics plus radial-tangential distortion.

`load_calib` reads the files users hand us (`data.calib`, an image folder's calib.txt):
- text: `fx fy cx cy [k1 k2 p1 p2 [k3]]` on the first non-comment line;
- YAML: EuRoC `sensor.yaml` (`intrinsics`, `distortion_coefficients`, `resolution`) or a ROS
  camera_info YAML (`camera_matrix.data`, `distortion_coefficients.data`, `image_width/height`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..errors import DatasetError
from ..types import Intrinsics
from .textio import parse_float, read_rows


@dataclass(frozen=True)
class Calibration:
    """Raw-image intrinsics, OpenCV distortion coefficients (k1 k2 p1 p2 [k3 ...]) and, if known, (w, h)."""

    intrinsics: Intrinsics
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(0))
    size: tuple[int, int] | None = None

    @property
    def distorted(self) -> bool:
        return bool(np.any(np.asarray(self.distortion) != 0.0))


def make_calibration(values: list[float], source: str, size: tuple[int, int] | None = None) -> Calibration:
    """From `fx fy cx cy [k1 k2 p1 p2 [k3]]` (4, 8 or 9 numbers; 5 to 8 distortion values also accepted)."""
    if len(values) < 4 or len(values) > 4 + 8 or len(values) in (5, 6, 7):
        raise DatasetError(f"{source}: calibration must be 'fx fy cx cy [k1 k2 p1 p2 [k3]]', got {len(values)} numbers")
    fx, fy, cx, cy = (float(v) for v in values[:4])
    if fx <= 0 or fy <= 0:
        raise DatasetError(f"{source}: focal lengths must be positive (fx={fx}, fy={fy})")
    return Calibration(Intrinsics(fx, fy, cx, cy), np.asarray([float(v) for v in values[4:]], np.float64), size)


def read_opencv_yaml(path: Path) -> dict[str, Any]:
    """YAML that may start with OpenCV's `%YAML:1.0` directive (which PyYAML rejects)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise DatasetError(f"cannot read calibration {path}: {exc}") from exc
    lines = [ln for ln in text.splitlines() if not ln.startswith("%")]
    try:
        data = yaml.safe_load("\n".join(lines)) or {}
    except yaml.YAMLError as exc:
        raise DatasetError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a YAML mapping")
    return data


def _calib_from_yaml(path: Path) -> Calibration:
    d = read_opencv_yaml(path)
    if "intrinsics" in d:  # EuRoC / Kalibr style
        model = d.get("distortion_model", "radial-tangential")
        if model not in ("radial-tangential", "radtan", "plumb_bob", "none"):
            raise DatasetError(f"{path}: distortion model {model!r} not supported (radial-tangential only)")
        res = d.get("resolution")
        size = (int(res[0]), int(res[1])) if res else None
        vals = [float(x) for x in d["intrinsics"]] + [float(x) for x in d.get("distortion_coefficients") or []]
        return make_calibration(vals, str(path), size)
    if "camera_matrix" in d:  # ROS camera_info YAML
        K = np.asarray(d["camera_matrix"]["data"], np.float64).reshape(3, 3)
        dist = [float(x) for x in (d.get("distortion_coefficients") or {}).get("data", [])]
        size = (int(d["image_width"]), int(d["image_height"])) if "image_width" in d else None
        return make_calibration([K[0, 0], K[1, 1], K[0, 2], K[1, 2]] + dist, str(path), size)
    raise DatasetError(f"{path}: no 'intrinsics' (EuRoC) or 'camera_matrix' (ROS) key in calibration YAML")


def load_calib(path: str | Path) -> Calibration:
    """Read a calibration file (see module docstring); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"calibration file not found: {path}")
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            return _calib_from_yaml(path)
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"{path}: malformed calibration YAML ({exc})") from exc
    rows = read_rows(path, what="calibration file")
    if not rows:
        raise DatasetError(f"calibration file {path} is empty")
    lineno, fields = rows[0]
    return make_calibration([parse_float(x, path, lineno, "calibration value") for x in fields], str(path))
