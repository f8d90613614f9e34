"""SO(3) / SE(3) in plain torch: batched, differentiable, device- and dtype-agnostic.

Conventions
-----------
* Rotations are (..., 3, 3) matrices, rigid transforms (..., 4, 4) homogeneous matrices.
* Tangent vectors of SE(3) are ``xi = [v, w]``: the **translation part first** (``v``, 3 values),
  then the rotation part (``w``, 3 values, axis * angle).  ``se3_exp(xi)`` is the matrix exponential of
  ``[[skew(w), v], [0, 0]]``, so ``se3_exp([v, 0])`` is a pure translation by ``v``.
* Perturbations are applied on the left by the frontend: ``T <- se3_exp(xi) @ T``.

Every function is safe (finite values *and* finite gradients) at zero angle and near an angle of pi:
closed forms are evaluated only where they are well conditioned and Taylor series elsewhere, and each
``torch.where`` branch is fed inputs for which it is finite, so no NaN leaks into the backward pass.
Nothing here touches CUDA at import.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "skew",
    "vee",
    "so3_exp",
    "so3_log",
    "se3_exp",
    "se3_log",
    "se3_inv",
    "se3_adjoint",
    "interpolate_pose",
    "pose_inv_np",
]


def _small_angle_threshold(dtype: torch.dtype) -> float:
    """theta below which the Taylor series (to theta^4) is used: eps**(1/4), the point where the
    closed forms start losing digits and the series' truncation error is still below eps."""
    return float(torch.finfo(dtype).eps) ** 0.25


def skew(w: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrix: ``skew(a) @ b == cross(a, b)``."""
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*w.shape[:-1], 3, 3)


def vee(W: Tensor) -> Tensor:
    """Inverse of :func:`skew` for (..., 3, 3); uses the antisymmetric part of ``W``."""
    return 0.5 * torch.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], dim=-1
    )


def _eye(n: int, like: Tensor) -> Tensor:
    return torch.eye(n, dtype=like.dtype, device=like.device)


def _so3_coeffs(theta2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3 as functions of t^2, safe at 0."""
    small = theta2 < _small_angle_threshold(theta2.dtype) ** 2
    t2s = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(t2s)
    s, c = torch.sin(t), torch.cos(t)
    A = torch.where(small, 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0, s / t)
    B = torch.where(small, 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0, (1.0 - c) / t2s)
    C = torch.where(small, 1.0 / 6.0 - theta2 / 120.0 + theta2 * theta2 / 5040.0, (t - s) / (t2s * t))
    return A, B, C


def so3_exp(w: Tensor) -> Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) rotation (Rodrigues)."""
    K = skew(w)
    A, B, _ = _so3_coeffs((w * w).sum(-1))
    return _eye(3, w) + A[..., None, None] * K + B[..., None, None] * (K @ K)


# cos(theta) below which the log switches to the symmetric-part formula (theta > ~2.5 rad). There
# sin(theta) > 0.6, so theta / sin(theta) loses at most a factor ~4 of precision in the generic branch.
_NEAR_PI_COS = -0.8


def so3_log(R: Tensor) -> Tensor:
    """(..., 3, 3) rotation -> (..., 3) axis-angle with angle in [0, pi]."""
    s = vee(R)  # sin(theta) * n
    ss = (s * s).sum(-1)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)  # cos(theta); atan2 needs no clamp

    small = ss < _small_angle_threshold(R.dtype) ** 2
    small = small & (c > 0)
    near_pi = c < _NEAR_PI_COS
    generic = ~(small | near_pi)

    # generic: theta = atan2(|s|, c), w = theta / sin(theta) * s
    ss_g = torch.where(generic, ss, torch.ones_like(ss))
    sin_g = torch.sqrt(ss_g)
    theta_g = torch.atan2(sin_g, torch.where(generic, c, torch.zeros_like(c)))
    w_generic = (theta_g / sin_g)[..., None] * s

    # small: theta / sin(theta) as a series in sin^2(theta) (= asin(x) / x, x = |s|)
    w_small = (1.0 + ss / 6.0 + 3.0 * ss * ss / 40.0)[..., None] * s

    # near pi: (R + R^T) / 2 - cos(theta) I = (1 - cos(theta)) n n^T; take its largest column.
    I3 = _eye(3, R)
    R_pi = torch.where(near_pi[..., None, None], R, torch.diag(R.new_tensor([1.0, -1.0, -1.0])).expand_as(R))
    c_pi = torch.where(near_pi, c, -torch.ones_like(c))
    M = 0.5 * (R_pi + R_pi.transpose(-1, -2)) - c_pi[..., None, None] * I3
    diag = torch.diagonal(M, dim1=-2, dim2=-1)
    col = torch.argmax(diag, dim=-1)  # diag_i = (1 - c) n_i^2 >= (1 - c) / 3
    v = torch.gather(M, -1, col[..., None, None].expand(*M.shape[:-1], 1)).squeeze(-1)
    n = v / torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    s_pi = torch.where(near_pi[..., None], s, torch.zeros_like(s))
    sin_pi = (n * s_pi).sum(-1, keepdim=True)
    n = torch.where(sin_pi < 0, -n, n)
    theta_pi = torch.atan2(sin_pi.abs(), c_pi[..., None])
    w_pi = theta_pi * n

    w = torch.where(small[..., None], w_small, w_generic)
    return torch.where(near_pi[..., None], w_pi, w)


def se3_exp(xi: Tensor) -> Tensor:
    """(..., 6) tangent ``[v, w]`` (translation part first) -> (..., 4, 4) transform."""
    v, w = xi[..., :3], xi[..., 3:]
    K = skew(w)
    K2 = K @ K
    A, B, C = _so3_coeffs((w * w).sum(-1))
    I3 = _eye(3, xi)
    R = I3 + A[..., None, None] * K + B[..., None, None] * K2
    V = I3 + B[..., None, None] * K + C[..., None, None] * K2
    t = (V @ v[..., None])[..., 0]
    return _compose(R, t)


def se3_log(T: Tensor) -> Tensor:
    """(..., 4, 4) transform -> (..., 6) tangent ``[v, w]`` with rotation angle in [0, pi]."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    w = so3_log(R)
    theta2 = (w * w).sum(-1)
    small = theta2 < _small_angle_threshold(T.dtype) ** 2
    t2s = torch.where(small, torch.ones_like(theta2), theta2)
    th = torch.sqrt(t2s)
    # V^-1 = I - K/2 + D K^2 with D = 1/t^2 - cot(t/2) / (2 t); finite up to t = pi (cot(pi/2) = 0).
    D_generic = 1.0 / t2s - torch.cos(0.5 * th) / (torch.sin(0.5 * th) * 2.0 * th)
    D = torch.where(small, 1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0, D_generic)
    K = skew(w)
    Vinv = _eye(3, T) - 0.5 * K + D[..., None, None] * (K @ K)
    v = (Vinv @ t[..., None])[..., 0]
    return torch.cat([v, w], dim=-1)


def _compose(R: Tensor, t: Tensor) -> Tensor:
    top = torch.cat([R, t[..., None]], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom = torch.cat([bottom[..., :3], torch.ones_like(bottom[..., 3:])], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def se3_inv(T: Tensor) -> Tensor:
    """Inverse of rigid transforms (..., 4, 4): ``[R^T, -R^T t]`` (assumes ``R`` is a rotation)."""
    Rt = T[..., :3, :3].transpose(-1, -2)
    t = T[..., :3, 3]
    return _compose(Rt, -(Rt @ t[..., None])[..., 0])


def se3_adjoint(T: Tensor) -> Tensor:
    """(..., 4, 4) -> (..., 6, 6) adjoint for the ``[v, w]`` order: ``T exp(xi) T^-1 = exp(Ad_T xi)``,
    ``Ad_T = [[R, skew(t) R], [0, R]]``."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    top = torch.cat([R, skew(t) @ R], dim=-1)
    bottom = torch.cat([torch.zeros_like(R), R], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def interpolate_pose(T0: Tensor, T1: Tensor, alpha: Tensor | float) -> Tensor:
    """Geodesic (screw-motion) interpolation ``T0 @ exp(alpha * log(T0^-1 @ T1))``.

    ``alpha`` is a float or a tensor broadcastable to the batch shape; 0 gives ``T0``, 1 gives ``T1``.
    The curve is the same whether the poses are given as T_wc or as T_cw (interpolating the inverses
    gives the inverse of the interpolation), so it may be used on either convention.
    """
    xi = se3_log(se3_inv(T0) @ T1)
    a = torch.as_tensor(alpha, dtype=xi.dtype, device=xi.device)
    return T0 @ se3_exp(a[..., None] * xi)


def pose_inv_np(T: np.ndarray) -> np.ndarray:
    """numpy inverse of rigid transforms (..., 4, 4)."""
    T = np.asarray(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T, dtype=np.result_type(T.dtype, np.float32))
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out

