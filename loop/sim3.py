"""Sim(3) between two 3-D point sets: Umeyama's closed form, and RANSAC around it.

Convention: a Sim(3) (s, R, t) maps a point p to s R p + t; as a 4x4 matrix [[sR, t], [0, 1]].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_POINTS = 3  # a Sim(3) has 7 degrees of freedom: three non-collinear points fix it


@dataclass
class Sim3:
    scale: float
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)

    def apply(self, p: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(p) @ self.rotation.T + self.translation

    def matrix(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.scale * self.rotation
        M[:3, 3] = self.translation
        return M

    def inverse(self) -> "Sim3":
        Rt = self.rotation.T
        return Sim3(1.0 / self.scale, Rt, -(Rt @ self.translation) / self.scale)

    @staticmethod
    def from_matrix(M: np.ndarray) -> "Sim3":
        A = np.asarray(M, float)[:3, :3]
        s = float(np.cbrt(np.linalg.det(A)))
        return Sim3(s, A / s, np.asarray(M, float)[:3, 3].copy())


def umeyama(src: np.ndarray, dst: np.ndarray) -> Sim3:
    """The least-squares Sim(3) with dst ~ s R src + t (Umeyama 1991). ValueError if degenerate."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < MIN_POINTS:
        raise ValueError(f"umeyama: need two (N>={MIN_POINTS}, 3) arrays of equal shape, got {src.shape}, "
                         f"{dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    var_s = float((a * a).sum() / len(a))
    if var_s <= 1e-18:
        raise ValueError("umeyama: source points coincide")
    cov = b.T @ a / len(a)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # a reflection is the best fit: take the nearest rotation
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float((D * np.diag(S)).sum() / var_s)
    if not np.isfinite(s) or s <= 0.0:
        raise ValueError("umeyama: degenerate configuration (collinear points?)")
    return Sim3(s, R, mu_d - s * R @ mu_s)


@dataclass
class RansacResult:
    sim3: Sim3
    inliers: np.ndarray  # (N,) bool


def ransac_umeyama(src: np.ndarray, dst: np.ndarray, iters: int, thresh: float,
                   rng: np.random.Generator | None = None, relative: bool = True) -> RansacResult | None:
    """RANSAC over minimal 3-point Umeyama fits, refit on the largest consensus set.

    A match is an inlier when |s R src + t - dst| < thresh, times the point's distance from the camera
    (|dst|) when `relative`: map depths are up to scale and their error grows with depth, so a fixed
    threshold in map units would favour near points (DPV-SLAM's 0.1 is in such relative units).
    Returns None with fewer than 3 matches or when no hypothesis has 3 inliers.
    """
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    n = src.shape[0]
    if n < MIN_POINTS:
        return None
    rng = rng or np.random.default_rng(0)
    tol = thresh * (np.linalg.norm(dst, axis=1) if relative else np.ones(n))
    # all hypotheses at once: 3 distinct matches each, batched closed-form fits, scored together
    picks = np.argsort(rng.random((max(1, int(iters)), n)), axis=1)[:, :MIN_POINTS]
    s, R, t, ok = _batched_umeyama(src[picks], dst[picks])
    pred = s[:, None, None] * np.einsum("hij,nj->hni", R, src) + t[:, None, :]
    inl = (np.linalg.norm(pred - dst[None], axis=2) < tol[None]) & ok[:, None]
    scores = inl.sum(axis=1)
    if scores.max() < MIN_POINTS:
        return None
    best = inl[int(np.argmax(scores))]
    for _ in range(3):  # refit on the consensus, re-score (a refit may gather more inliers)
        try:
            model = umeyama(src[best], dst[best])
        except ValueError:
            return None
        inl = np.linalg.norm(model.apply(src) - dst, axis=1) < tol
        if inl.sum() < MIN_POINTS or (inl == best).all():
            break
        best = inl
    return RansacResult(model, best)


def _batched_umeyama(src: np.ndarray, dst: np.ndarray):
    """Umeyama for many small sets at once: src, dst (H, k, 3) -> (s (H,), R (H,3,3), t (H,3), valid (H,))."""
    mu_s, mu_d = src.mean(1), dst.mean(1)
    a, b = src - mu_s[:, None], dst - mu_d[:, None]
    var_s = (a * a).sum(axis=(1, 2)) / src.shape[1]
    cov = np.einsum("hki,hkj->hij", b, a) / src.shape[1]
    U, D, Vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    sign[sign == 0] = 1.0
    S = np.ones((len(src), 3))
    S[:, 2] = sign
    R = np.einsum("hij,hj,hjk->hik", U, S, Vt)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (D * S).sum(1) / var_s
    valid = np.isfinite(s) & (s > 0) & (var_s > 1e-18)
    s = np.where(valid, s, 1.0)
    t = mu_d - s[:, None] * np.einsum("hij,hj->hi", R, mu_s)
    return s, R, t, valid
