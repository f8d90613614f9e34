"""Pyramidal Lucas-Kanade between two frames, with forward-backward consistency and photometric weights."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class LKParams:
    window: int = 11  # FrontendConfig.lk_window's default
    levels: int = 3
    fb_sigma: float = 3.0  # forward-backward error (px) at which the weight halves
    photo_sigma: float = 100.0  # mean window error (grey levels) at which the weight halves
    max_fb: float = 2.0  # beyond this the track is declared lost


class PyramidCache:
    """The grey images LK may still need, by frame id.

    (OpenCV's Python binding of calcOpticalFlowPyrLK takes images, not prebuilt pyramids.)
    """

    def __init__(self, params: LKParams) -> None:
        self.params = params
        self._pyr: dict[int, np.ndarray] = {}

    def add(self, frame_id: int, gray: np.ndarray) -> None:
        self._pyr[frame_id] = gray

    def get(self, frame_id: int) -> np.ndarray:
        return self._pyr[frame_id]

    def __contains__(self, frame_id: int) -> bool:
        return frame_id in self._pyr

    def drop(self, frame_id: int) -> None:
        self._pyr.pop(frame_id, None)

    def keep_only(self, frame_ids: set[int]) -> None:
        for f in [f for f in self._pyr if f not in frame_ids]:
            del self._pyr[f]


@dataclass
class TrackResult:
    xy: np.ndarray  # (M, 2) tracked positions in the target image
    weight: np.ndarray  # (M,) confidence in [0, 1]
    ok: np.ndarray  # (M,) bool: found, consistent, inside the image
    fb_error: np.ndarray  # (M,)


def track_points(cache: PyramidCache, src: int, dst: int, pts: np.ndarray, guess: np.ndarray | None,
                 image_size: tuple[int, int]) -> TrackResult:
    """Track `pts` from frame `src` to `dst`, starting at `guess` (e.g. the current reprojection).

    Weight = 1 / (1 + (fb/fb_sigma)^2) * 1 / (1 + (err/photo_sigma)^2): forward-backward consistency and
    the photometric error of the LK window.
    """
    p = cache.params
    m = pts.shape[0]
    if m == 0:
        z = np.zeros((0,))
        return TrackResult(np.zeros((0, 2)), z, z.astype(bool), z)
    win = (p.window, p.window)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    p0 = pts.astype(np.float32).reshape(-1, 1, 2)
    flags = 0
    init = None
    if guess is not None:
        init = guess.astype(np.float32).reshape(-1, 1, 2).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st1, err = cv2.calcOpticalFlowPyrLK(cache.get(src), cache.get(dst), p0, init, winSize=win,
                                            maxLevel=p.levels, criteria=criteria, flags=flags)
    p0r, st2, _ = cv2.calcOpticalFlowPyrLK(cache.get(dst), cache.get(src), p1, p0.copy(), winSize=win,
                                           maxLevel=p.levels, criteria=criteria,
                                           flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p1 = p1.reshape(-1, 2).astype(np.float64)
    fb = np.linalg.norm(p0r.reshape(-1, 2) - pts, axis=1)
    err = np.nan_to_num(err.reshape(-1), nan=1e3, posinf=1e3).astype(np.float64)
    w_img, h_img = image_size
    inside = (p1[:, 0] >= 0) & (p1[:, 0] <= w_img - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h_img - 1)
    ok = (st1.reshape(-1) == 1) & (st2.reshape(-1) == 1) & np.isfinite(p1).all(axis=1) & inside & (fb < p.max_fb)
    weight = 1.0 / (1.0 + (fb / p.fb_sigma) ** 2) / (1.0 + (err / p.photo_sigma) ** 2)
    weight = np.where(ok, weight, 0.0)
    return TrackResult(p1, weight, ok, fb)


def global_shift(src: np.ndarray, dst: np.ndarray, scale: int = 4) -> np.ndarray:
    """The dominant image translation from `src` to `dst` (pixels), by phase correlation at 1/scale.

    A prior for LK where a pose prediction is missing or wrong: yaw makes most of the flow a shift, and
    small images have too few pyramid levels for LK to bridge tens of pixels on its own.
    """
    h, w = src.shape[:2]
    size = (max(8, w // scale), max(8, h // scale))
    a = cv2.resize(src, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    b = cv2.resize(dst, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    window = cv2.createHanningWindow(size, cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(a, b, window)
    return np.array([dx * w / size[0], dy * h / size[1]])


class LKFlowEstimator:
    """The classical frontend's flow/weight measurement between two arbitrary images (proximity loop edges):
    the same pyramidal LK, forward-backward and photometric weights as tracking. A plain object (not a
    closure) so that it can be handed to the map worker process."""

    def __init__(self, params: LKParams) -> None:
        self.params = params

    def __call__(self, src: np.ndarray, dst: np.ndarray, pts: np.ndarray,
                 guess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cache = PyramidCache(self.params)
        a = cv2.cvtColor(src, cv2.COLOR_RGB2GRAY) if src.ndim == 3 else src
        b = cv2.cvtColor(dst, cv2.COLOR_RGB2GRAY) if dst.ndim == 3 else dst
        cache.add(0, a)
        cache.add(1, b)
        res = track_points(cache, 0, 1, np.asarray(pts, float), np.asarray(guess, float), (b.shape[1], b.shape[0]))
        return res.xy, np.repeat(res.weight[:, None], 2, axis=1)
