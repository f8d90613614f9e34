"""Image-structure prior map for the classical frontend: where Lucas-Kanade can track (Shi-Tomasi)."""
from __future__ import annotations

import cv2
import numpy as np


def structure_prior(gray: np.ndarray, stride: int = 4, border: int = 8, block: int = 5) -> np.ndarray:
    """Min-eigenvalue corner response max-pooled to 1/stride resolution, zero within `border` px of the edge.

    It plays the role of the learned prior weight map W^p: high where a patch is well conditioned.
    """
    response = cv2.cornerMinEigenVal(gray, blockSize=block, ksize=3)
    h, w = response.shape
    hs, ws = h // stride, w // stride
    pooled = response[: hs * stride, : ws * stride].reshape(hs, stride, ws, stride).max(axis=(1, 3))
    b = int(np.ceil(border / stride))
    if b > 0:
        pooled[:b, :] = 0
        pooled[-b:, :] = 0
        pooled[:, :b] = 0
        pooled[:, -b:] = 0
    return pooled.astype(np.float32)
