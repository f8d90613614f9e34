"""Image file decoding for the readers: RGB channel order, errors that name the file."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import DatasetError


def _bgr_to_rgb(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return img


def read_image(path: str | Path) -> np.ndarray:
    """Grey (HxW) or RGB (HxWx3) array, uint8 or uint16 as stored; DatasetError naming a missing/bad file."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"cannot decode image {path}")
    return _bgr_to_rgb(img)


def decode_image(data: bytes | np.ndarray, name: str) -> np.ndarray:
    """Decode an in-memory compressed image (png/jpeg...) like `read_image`."""
    buf = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data.astype(np.uint8, copy=False)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise DatasetError(f"cannot decode compressed image {name}")
    return _bgr_to_rgb(img)


def read_depth_png(path: Path, scale: float) -> np.ndarray:
    """16-bit depth PNG -> float32 metres (value / scale; 0 stays 0 = invalid)."""
    img = read_image(path)
    if img.ndim != 2 or img.dtype != np.uint16:
        raise DatasetError(f"depth image {path} is not a single-channel 16-bit PNG")
    return img.astype(np.float32) / np.float32(scale)
