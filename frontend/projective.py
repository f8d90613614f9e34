"""Pinhole geometry of patches: unprojection, transfer into target frames, analytic Jacobians.

Conventions (shared with :mod:`.ba`):

* poses are world-to-camera ``T_cw`` as (N, 4, 4) tensors;
* a patch hosted by frame ``h`` with centre pixel (x, y) and inverse depth d is the homogeneous point
  ``P = [(x - cx) / fx, (y - cy) / fy, 1, d]`` of the host camera (``P[:3] / d`` is the 3-D point), so
  points at infinity (d = 0) are ordinary;
* an edge (i, j, k) sends patch k from its host frame i into target frame j:
  ``X = T_cw[j] @ inv(T_cw[i]) @ P`` and ``(x, y) = (fx X/Z + cx, fy Y/Z + cy)`` with frame j's intrinsics;
* intrinsics are ``[fx, fy, cx, cy]``: a (4,) tensor shared by all frames or (N, 4) per frame;
* Jacobians are taken w.r.t. left perturbations ``T_cw <- se3_exp(xi) @ T_cw`` with ``xi = [v, w]``
  (translation part first, see :mod:`.lie`).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from .lie import se3_inv

__all__ = ["DEFAULT_MIN_DEPTH", "as_intrinsics", "unproject_patches", "relative_poses", "transform_and_project"]

#: A projection is valid when the point's depth in the target camera exceeds this (scene units). It
#: equals 1 / the bundle adjuster's default ``max_inv_depth``: no point may come closer to a target
#: camera than a patch may be to its host.
DEFAULT_MIN_DEPTH = 0.1

# |Z| below which a homogeneous depth is replaced before dividing, so that values and gradients of
# invalid edges stay finite (they are masked by ``valid``).
_TINY = 1e-6


def as_intrinsics(intrinsics: Tensor | Sequence[float], like: Tensor) -> Tensor:
    """Intrinsics as a tensor of ``like``'s dtype and device: (4,) or (N, 4)."""
    K = torch.as_tensor(intrinsics, dtype=like.dtype, device=like.device)
    if K.shape[-1] != 4 or K.dim() not in (1, 2):
        raise ValueError(f"intrinsics must be (4,) or (N, 4) [fx, fy, cx, cy], got shape {tuple(K.shape)}")
    return K


def _per_item(K: Tensor, index: Tensor | None) -> Tensor:
    """(4,) -> (4,) broadcastable; (N, 4) -> (E, 4) rows picked by ``index``."""
    if K.dim() == 1:
        return K
    if index is None:
        raise ValueError("per-frame intrinsics (N, 4) need a frame index")
    return K[index]


def unproject_patches(
    xy: Tensor, inv_depth: Tensor, intrinsics: Tensor | Sequence[float], host: Tensor | None = None
) -> Tensor:
    """Homogeneous host-camera points ``P = [(x-cx)/fx, (y-cy)/fy, 1, d]`` (M, 4).

    ``xy`` (M, 2) pixel centres, ``inv_depth`` (M,), ``intrinsics`` (4,), (M, 4) per patch, or (N, 4)
    per frame together with ``host`` (M,) the host frame of each patch.
    """
    K = as_intrinsics(intrinsics, xy)
    if K.dim() == 2 and host is not None:
        K = K[host]
    fx, fy, cx, cy = K.unbind(-1)
    u = (xy[..., 0] - cx) / fx
    v = (xy[..., 1] - cy) / fy
    return torch.stack([u, v, torch.ones_like(u), inv_depth.to(xy.dtype)], dim=-1)


def relative_poses(poses_cw: Tensor, ii: Tensor, jj: Tensor) -> Tensor:
    """``T_cw[jj] @ inv(T_cw[ii])`` (E, 4, 4): host-to-target transforms of the edges.

    When there are more edges than frame pairs, all N x N products are formed once and gathered.
    """
    N = poses_cw.shape[0]
    if N * N <= ii.shape[0]:
        pairs = poses_cw[None, :] @ se3_inv(poses_cw)[:, None]  # [i, j] = T_j @ T_i^-1
        return pairs.reshape(N * N, 4, 4)[ii * N + jj]
    return poses_cw[jj] @ se3_inv(poses_cw[ii])


def transform_and_project(
    poses_cw: Tensor,
    P: Tensor,
    intrinsics: Tensor | Sequence[float],
    ii: Tensor,
    jj: Tensor,
    kk: Tensor,
    jacobian: bool = False,
    min_depth: float = DEFAULT_MIN_DEPTH,
):
    """Project patches into target frames.

    Args:
        poses_cw: (N, 4, 4) world-to-camera poses.
        P: (M, 4) homogeneous host-camera points from :func:`unproject_patches`.
        intrinsics: (4,) shared or (N, 4) per frame (the target frame's row is used to project).
        ii, jj, kk: (E,) host frame, target frame and patch index of each edge.
        jacobian: also return the analytic Jacobians of ``coords``.
        min_depth: an edge is valid when the point's depth in the target exceeds this.

    Returns:
        ``coords`` (E, 2) pixels in the target (meaningless where not valid), ``z`` (E,) depth in the
        target (+inf for a point at infinity in front of the camera), ``valid`` (E,) bool ``z > min_depth``;
        with ``jacobian=True`` additionally ``J_pose_host`` (E, 2, 6), ``J_pose_target`` (E, 2, 6) and
        ``J_depth`` (E, 2, 1): derivatives of ``coords`` w.r.t. left perturbations of ``T_cw[ii]``,
        ``T_cw[jj]`` and w.r.t. the patch inverse depth.
    """
    K = as_intrinsics(intrinsics, P)
    Tij = relative_poses(poses_cw, ii, jj)  # (E, 4, 4)
    Pk = P[kk]
    X4 = (Tij @ Pk[..., None])[..., 0]  # (E, 4), X4[:, 3] == inverse depth
    X, Y, Z, W = X4.unbind(-1)

    W_safe = torch.where(W == 0, torch.ones_like(W), W)
    inf = torch.full_like(Z, float("inf"))
    z = torch.where(W == 0, torch.where(Z > 0, inf, -inf), Z / W_safe)
    valid = z > min_depth

    Z_safe = torch.where(Z.abs() < _TINY, torch.full_like(Z, _TINY), Z)
    iz = 1.0 / Z_safe
    fx, fy, cx, cy = _per_item(K, jj).unbind(-1)
    coords = torch.stack([fx * X * iz + cx, fy * Y * iz + cy], dim=-1)
    if not jacobian:
        return coords, z, valid

    # d coords / d X4 (2x4, last column zero) times d X4 / d xi_target = [W I, -skew(X); 0]
    o = torch.zeros_like(Z)
    xz, yz = X * iz, Y * iz
    J_target = torch.stack(
        [
            fx * W * iz, o, -fx * W * xz * iz, -fx * xz * yz, fx * (1.0 + xz * xz), -fx * yz,
            o, fy * W * iz, -fy * W * yz * iz, -fy * (1.0 + yz * yz), fy * xz * yz, fy * xz,
        ],
        dim=-1,
    ).reshape(-1, 2, 6)

    # host: Tij @ exp(-xi) @ P ~ X - R (d v + w x P3) with P = [P3, d], so with M = dcoords/dX3 @ R:
    # J_host = [-d M, M @ skew(P3)], and each row m of M @ skew(P3) is cross(m, P3).
    R, t = Tij[:, :3, :3], Tij[:, :3, 3]
    Jp = torch.stack([fx * iz, o, -fx * xz * iz, o, fy * iz, -fy * yz * iz], dim=-1).reshape(-1, 2, 3)
    Mr = Jp @ R
    P3 = Pk[:, None, :3].expand_as(Mr)
    J_host = torch.cat([-W[:, None, None] * Mr, torch.linalg.cross(Mr, P3, dim=-1)], dim=-1)

    # d X4 / d inverse depth = Tij[:, :, 3] = [t, 1]; the projection ignores W.
    J_depth = torch.stack(
        [fx * iz * (t[:, 0] - xz * t[:, 2]), fy * iz * (t[:, 1] - yz * t[:, 2])], dim=-1
    )[..., None]
    return coords, z, valid, J_host, J_target, J_depth
