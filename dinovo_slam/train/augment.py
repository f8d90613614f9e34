"""Augmentation of training clips: photometric jitter and scale, the same for every frame of a clip.

Photometric: brightness, contrast, saturation, per-channel gain and gamma (the network must not rely on
exposure). Scale: a monocular system cannot observe metric scale, so the scene is rescaled by a random
factor (translations and depths together), which keeps the ground truth consistent while the network sees
every depth range. Spatial: an optional random crop, with the principal point moved to match.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Augmentation:
    brightness: float = 0.2  # gain drawn from [1 - b, 1 + b]
    contrast: float = 0.2
    saturation: float = 0.2
    channel_gain: float = 0.05
    gamma: float = 0.2
    scale_range: tuple[float, float] = (0.5, 2.0)  # metric rescaling, drawn log-uniformly
    crop: tuple[int, int] | None = None  # (height, width) of a random crop; None keeps the full image

    def __call__(self, images: np.ndarray, depths: np.ndarray, poses_wc: np.ndarray, K: np.ndarray,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        images = self.photometric(images, rng)
        depths, poses_wc = self.rescale(depths, poses_wc, rng)
        if self.crop is not None:
            images, depths, K = self.random_crop(images, depths, K, rng)
        return images, depths, poses_wc, K

    def photometric(self, images: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x = images.astype(np.float32) / 255.0
        x = x * rng.uniform(1 - self.brightness, 1 + self.brightness)
        mean = x.mean(axis=(1, 2, 3), keepdims=True)
        x = (x - mean) * rng.uniform(1 - self.contrast, 1 + self.contrast) + mean
        grey = x.mean(axis=3, keepdims=True)
        x = (x - grey) * rng.uniform(1 - self.saturation, 1 + self.saturation) + grey
        x = x * rng.uniform(1 - self.channel_gain, 1 + self.channel_gain, size=3).astype(np.float32)
        x = np.clip(x, 0.0, 1.0) ** rng.uniform(1 - self.gamma, 1 + self.gamma)
        return np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)

    def rescale(self, depths: np.ndarray, poses_wc: np.ndarray,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.scale_range
        s = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        poses = poses_wc.copy()
        poses[:, :3, 3] *= s
        return depths * s, poses  # invalid depth (0) stays 0

    def random_crop(self, images: np.ndarray, depths: np.ndarray, K: np.ndarray,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        h, w = self.crop
        H, W = images.shape[1:3]
        if h > H or w > W:
            raise ValueError(f"crop {w}x{h} is larger than the images ({W}x{H})")
        top, left = int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1))
        K = np.array([K[0], K[1], K[2] - left, K[3] - top], dtype=np.float64)
        return images[:, top:top + h, left:left + w], depths[:, top:top + h, left:left + w], K
