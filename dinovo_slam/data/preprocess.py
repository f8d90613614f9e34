"""Per-sequence image preprocessing: undistort -> resize -> centre crop to a multiple.

Undistortion keeps the same camera matrix K for the output image (as DPVO/DROID do): the undistortion
maps are computed once per sequence with `cv2.initUndistortRectifyMap(K, dist, None, K, ...)`, so the
intrinsics after undistortion equal the raw ones; corners that have no source pixel stay black.
Resizing by `resize` and cropping use the pixel-centre convention of `Intrinsics.scaled`/`.cropped`:
a raw (undistorted) pixel (u, v) lands at ((u + 0.5) * sx - 0.5 - left, (v + 0.5) * sy - 0.5 - top).
Output images are uint8 HxWx3 RGB (grayscale replicated).
"""
from __future__ import annotations

import cv2
import numpy as np

from ..errors import DatasetError
from ..types import Intrinsics
from .calib import Calibration


def to_uint8(img: np.ndarray) -> np.ndarray:
    """uint8 as is; uint16 scaled by 255/65535; float images assumed in [0, 1]."""
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        return ((img.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    if np.issubdtype(img.dtype, np.floating):
        return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
    raise DatasetError(f"unsupported image dtype {img.dtype}")


def to_rgb(img: np.ndarray) -> np.ndarray:
    """HxW / HxWx1 grey -> HxWx3; HxWx4 -> drop alpha; HxWx3 unchanged (assumed RGB already)."""
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 1:
        return np.repeat(img, 3, axis=2)
    return np.ascontiguousarray(img[:, :, :3])


class Preprocessor:
    """Undistortion maps, resize factors and crop window of one sequence; maps built once."""

    def __init__(self, calib: Calibration, size: tuple[int, int], resize: float = 1.0, multiple: int = 1) -> None:
        w, h = int(size[0]), int(size[1])
        self.raw_size = (w, h)
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        if calib.distorted:
            K = calib.intrinsics.matrix()
            self._maps = cv2.initUndistortRectifyMap(K, np.asarray(calib.distortion, np.float64), None, K,
                                                     (w, h), cv2.CV_32FC1)
        rw, rh = (w, h) if resize == 1.0 else (max(1, round(w * resize)), max(1, round(h * resize)))
        self.resized_size = (rw, rh)
        self.sx, self.sy = rw / w, rh / h
        cw, ch = rw // multiple * multiple, rh // multiple * multiple
        if cw == 0 or ch == 0:
            raise DatasetError(f"image of {w}x{h} resized to {rw}x{rh} is smaller than data.multiple={multiple}")
        self.left, self.top = (rw - cw) // 2, (rh - ch) // 2
        self.size = (cw, ch)
        K = calib.intrinsics if (rw, rh) == (w, h) else calib.intrinsics.scaled(self.sx, self.sy)
        self.intrinsics: Intrinsics = K.cropped(self.left, self.top)

    def _geometry(self, img: np.ndarray, interp_remap: int, interp_resize: int) -> np.ndarray:
        if self._maps is not None:
            img = cv2.remap(img, self._maps[0], self._maps[1], interp_remap, borderMode=cv2.BORDER_CONSTANT)
        if self.resized_size != self.raw_size:
            img = cv2.resize(img, self.resized_size, interpolation=interp_resize)
        cw, ch = self.size
        return img[self.top:self.top + ch, self.left:self.left + cw]

    def image(self, img: np.ndarray) -> np.ndarray:
        """Raw image (grey or RGB, any supported dtype) -> uint8 HxWx3 RGB at the output size."""
        img = to_uint8(img)
        if img.ndim == 3 and img.shape[2] == 1:
            img = img[:, :, 0]
        shrink = self.sx < 1.0 or self.sy < 1.0
        out = self._geometry(img, cv2.INTER_LINEAR, cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        return np.ascontiguousarray(to_rgb(out))

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """Raw depth map (metres, 0 = invalid) -> float32 HxW at the output size (nearest neighbour)."""
        out = self._geometry(depth.astype(np.float32), cv2.INTER_NEAREST, cv2.INTER_NEAREST_EXACT)
        return np.ascontiguousarray(out)

    def point(self, uv: np.ndarray) -> np.ndarray:
        """Pixel(s) of the undistorted raw image -> pixel(s) of the output image."""
        uv = np.asarray(uv, np.float64)
        s = np.array([self.sx, self.sy])
        return (uv + 0.5) * s - 0.5 - np.array([self.left, self.top])
