"""Differentiable sparse bundle adjustment over the optimisation window (pure torch).

Problem: poses ``T_cw`` (N, 4, 4), patches (pixel centre ``patch_xy`` in the host, inverse depth) and
edges ``(ii, jj, kk)`` = (host frame, target frame, patch) with a measured ``target`` pixel (E, 2) and a
per-axis ``weight`` (E, 2).  The cost is

    sum_e sum_a  weight[e, a] * (target[e, a] - proj_e[a])**2 ,

minimised by Gauss-Newton over 6 left-perturbation parameters per free pose (``T <- se3_exp(xi) @ T``,
``xi = [v, w]``) and one inverse depth per free patch.

Masking, re-evaluated at every iteration: an edge gets weight 0 when its host equals its target, when
the point's depth in the target is not above ``min_depth`` (behind or too close), when the residual norm
``|target - proj|`` exceeds ``max_residual`` pixels, or when its target / weight are not finite.

Damping (Levenberg style, added to the diagonal of the normal equations before elimination, so the step
is exactly that of the dense damped system ``(H + D) delta = b``):

* inverse depths: ``H_dd + damping`` (absolute, as in DPVO; a patch without valid edges keeps its depth);
* poses: ``H_pp + damping * (diag(H_pp) + 1)``: Marquardt scaling (a relative 1e-4 barely shortens a
  well-observed step) plus the same absolute ridge, which keeps poses without valid edges in place and
  keeps the reduced system positive definite along the monocular scale direction, which the single fixed
  window pose leaves unobserved.

Solve: the depths are eliminated by the Schur complement (``H_dd`` is diagonal, one depth per patch),
``S = H_pp - H_pd H_dd^-1 H_dp`` is factored by Cholesky (falling back to a least-squares solve if the
factorisation fails), the depth steps are back-substituted, and the inverse depths are clamped into
``[min_inv_depth, max_inv_depth]``.  The normal equations are assembled without any Python loop over
edges: each edge's 6x6 pose blocks and its pose-depth rows are summed into place with ``index_add``
(O(E) work). The reduced system is dense over the free poses and the pose-depth block is dense over
patches x poses: right for a sliding window (tens of frames), not for a global problem of thousands.

Everything is out-of-place and differentiable: gradients flow from the returned poses and depths into
``target``, ``weight``, the input poses and depths (masks and clamps are piecewise constant).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from .lie import se3_exp
from .projective import DEFAULT_MIN_DEPTH, as_intrinsics, transform_and_project, unproject_patches

__all__ = ["bundle_adjust", "reprojection_residuals", "linearize"]


def _patch_hosts(K: Tensor, ii: Tensor, kk: Tensor, num_patches: int) -> Tensor | None:
    """Host frame of each patch (from its edges), needed only for per-frame intrinsics."""
    if K.dim() == 1:
        return None
    return torch.zeros(num_patches, dtype=ii.dtype, device=ii.device).scatter(0, kk, ii)


def linearize(
    poses_cw: Tensor,
    patch_xy: Tensor,
    inv_depth: Tensor,
    intrinsics: Tensor | Sequence[float],
    ii: Tensor,
    jj: Tensor,
    kk: Tensor,
    target: Tensor,
    weight: Tensor,
    max_residual: float = 128.0,
    min_depth: float = DEFAULT_MIN_DEPTH,
    jacobian: bool = True,
):
    """Masked residuals (and Jacobians) of all edges at the current estimate.

    Returns ``r`` (E, 2) = target - proj, ``w`` (E, 2) weights, ``mask`` (E,) bool, and with
    ``jacobian`` the coordinate Jacobians ``J_host``, ``J_target`` (E, 2, 6), ``J_depth`` (E, 2, 1).
    Masked edges have ``r``, ``w`` and Jacobians exactly zero (not merely weighted by zero), so that
    non-finite values of rejected edges never reach the sums or their gradients.
    """
    K = as_intrinsics(intrinsics, poses_cw)
    host = _patch_hosts(K, ii, kk, patch_xy.shape[0])
    P = unproject_patches(patch_xy, inv_depth, K, host)
    out = transform_and_project(poses_cw, P, K, ii, jj, kk, jacobian=jacobian, min_depth=min_depth)
    coords, _, valid = out[:3]
    r = target - coords
    mask = valid & (ii != jj) & torch.isfinite(r).all(-1) & torch.isfinite(weight).all(-1)
    mask = mask & ((r * r).sum(-1) < max_residual * max_residual)
    m2 = mask[:, None]
    r = torch.where(m2, r, torch.zeros_like(r))
    w = torch.where(m2, weight.to(r.dtype), torch.zeros_like(r))
    if not jacobian:
        return r, w, mask
    m3 = mask[:, None, None]
    Ji, Jj, Jd = (torch.where(m3, J, torch.zeros_like(J)) for J in out[3:])
    return r, w, mask, Ji, Jj, Jd


def _normal_equations(
    r: Tensor, w: Tensor, Ji: Tensor, Jj: Tensor, Jd: Tensor, a: Tensor, b: Tensor, kk: Tensor, n: int, M: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Assemble ``H_pp`` (6n, 6n), ``b_p`` (6n,), ``H_pd`` (6n, M), ``H_dd`` (M,), ``b_d`` (M,).

    ``a`` / ``b`` are the host / target pose blocks of the edges (``n`` for a fixed pose: fixed poses share
    that extra block, dropped at the end). Each edge contributes four 6x6 blocks (host-host, host-target,
    target-host, target-target), summed into the (n + 1)^2 block grid with ``index_add``: O(E) work, where
    laying the Jacobians out densely over all poses costs O(E n^2). A masked edge has zero Jacobians, so it
    adds nothing wherever it points.
    """
    n1, m = n + 1, 6 * n
    wJi, wJj = w[..., None] * Ji, w[..., None] * Jj  # (E, 2, 6)
    Hii = wJi.transpose(1, 2) @ Ji
    Hij = wJi.transpose(1, 2) @ Jj
    Hjj = wJj.transpose(1, 2) @ Jj
    blocks = torch.zeros(n1 * n1, 6, 6, dtype=r.dtype, device=r.device)
    blocks = (blocks.index_add(0, a * n1 + a, Hii).index_add(0, a * n1 + b, Hij)
              .index_add(0, b * n1 + a, Hij.transpose(1, 2)).index_add(0, b * n1 + b, Hjj))
    H = blocks.view(n1, n1, 6, 6).permute(0, 2, 1, 3).reshape(6 * n1, 6 * n1)[:m, :m]
    gi = (wJi * r[..., None]).sum(1)  # (E, 6)
    gj = (wJj * r[..., None]).sum(1)
    bp = torch.zeros(n1, 6, dtype=r.dtype, device=r.device).index_add(0, a, gi).index_add(0, b, gj).reshape(-1)[:m]
    jd = Jd[..., 0]  # (E, 2)
    pi = (wJi * jd[..., None]).sum(1)  # host pose-depth coupling (E, 6)
    pj = (wJj * jd[..., None]).sum(1)
    Epd = (torch.zeros(M * n1, 6, dtype=r.dtype, device=r.device).index_add(0, kk * n1 + a, pi)
           .index_add(0, kk * n1 + b, pj).view(M, 6 * n1)[:, :m].T)
    C = torch.zeros(M, dtype=r.dtype, device=r.device).index_add(0, kk, (w * jd * jd).sum(-1))
    bd = torch.zeros(M, dtype=r.dtype, device=r.device).index_add(0, kk, (w * jd * r).sum(-1))
    return H, bp, Epd, C, bd


def _solve_spd(S: Tensor, y: Tensor) -> Tensor:
    """Solve ``S x = y`` for a symmetric (ideally positive definite) ``S``: Cholesky, or least squares."""
    L, info = torch.linalg.cholesky_ex(S)
    if int(info) == 0:
        return torch.cholesky_solve(y[:, None], L)[:, 0]
    if S.device.type == "cpu":
        return torch.linalg.lstsq(S, y[:, None], driver="gelsd").solution[:, 0]
    return torch.linalg.pinv(S, hermitian=True) @ y


def bundle_adjust(
    poses_cw: Tensor,
    patch_xy: Tensor,
    inv_depth: Tensor,
    intrinsics: Tensor | Sequence[float],
    ii: Tensor,
    jj: Tensor,
    kk: Tensor,
    target: Tensor,
    weight: Tensor,
    fixed_poses: Tensor,
    iterations: int = 2,
    damping: float = 1e-4,
    max_residual: float = 128.0,
    min_inv_depth: float = 1e-4,
    max_inv_depth: float = 10.0,
    optimize_depth: Tensor | None = None,
    *,
    min_depth: float | None = None,
) -> tuple[Tensor, Tensor]:
    """Weighted Gauss-Newton bundle adjustment; returns ``(poses_cw_new, inv_depth_new)``.

    Args:
        poses_cw: (N, 4, 4) world-to-camera poses of the window.
        patch_xy: (M, 2) patch centres in their host frames (pixels).
        inv_depth: (M,) patch inverse depths (host frame).
        intrinsics: (4,) ``[fx, fy, cx, cy]`` shared, or (N, 4) per frame.
        ii, jj, kk: (E,) long: host frame, target frame, patch of each edge (``ii`` must be the host of
            patch ``kk``).
        target: (E, 2) measured pixel of each edge in its target frame.
        weight: (E, 2) per-axis weight of the squared residual.
        fixed_poses: (N,) bool, True for poses held constant (the caller fixes the first window pose).
        iterations: Gauss-Newton iterations.
        damping: Levenberg-Marquardt damping (see the module docstring for how it is applied).
        max_residual: edges whose residual norm exceeds this many pixels are ignored.
        min_inv_depth, max_inv_depth: clamp of the updated inverse depths.
        optimize_depth: (M,) bool of patches whose depth is free (default: all).
        min_depth: an edge is ignored unless the point's depth in the target exceeds this
            (default ``1 / max_inv_depth``: as near as a patch may be to its host).
    """
    if min_depth is None:
        min_depth = 1.0 / max_inv_depth
    dtype, device = poses_cw.dtype, poses_cw.device
    K = as_intrinsics(intrinsics, poses_cw)
    M = patch_xy.shape[0]
    fixed_poses = torch.as_tensor(fixed_poses, dtype=torch.bool, device=device)
    free = ~fixed_poses
    n = int(free.sum())
    # free pose -> its block 0..n-1, fixed pose -> dummy block n (dropped after assembly)
    fidx = torch.where(free, torch.cumsum(free.long(), 0) - 1, torch.full_like(free, n, dtype=torch.long))
    a, b = fidx[ii], fidx[jj]
    if optimize_depth is None:
        depth_free = torch.ones(M, dtype=torch.bool, device=device)
    else:
        depth_free = torch.as_tensor(optimize_depth, dtype=torch.bool, device=device)
    depth_free_e = depth_free[kk].to(dtype)[:, None, None]

    T, d = poses_cw, inv_depth
    for _ in range(iterations):
        r, w, _, Ji, Jj, Jd = linearize(
            T, patch_xy, d, K, ii, jj, kk, target, weight, max_residual=max_residual, min_depth=min_depth
        )
        Jd = Jd * depth_free_e
        H, bp, Epd, C, bd = _normal_equations(r, w, Ji, Jj, Jd, a, b, kk, n, M)
        C = C + damping

        Q = 1.0 / C
        if n > 0:
            H = H + torch.diag(damping * (torch.diagonal(H) + 1.0))
            S = H - (Epd * Q) @ Epd.T
            y = bp - Epd @ (Q * bd)
            dp = _solve_spd(0.5 * (S + S.T), y)
            dd = Q * (bd - Epd.T @ dp)
            xi = torch.cat([dp.view(n, 6), torch.zeros(1, 6, dtype=dtype, device=device)])[fidx]
            T = se3_exp(xi) @ T
        else:
            dd = Q * bd
        d = torch.where(depth_free, (d + dd).clamp(min_inv_depth, max_inv_depth), d)
    return T, d


def reprojection_residuals(
    poses_cw: Tensor,
    patch_xy: Tensor,
    inv_depth: Tensor,
    intrinsics: Tensor | Sequence[float],
    ii: Tensor,
    jj: Tensor,
    kk: Tensor,
    target: Tensor,
    weight: Tensor | None = None,
    max_residual: float = 128.0,
    min_depth: float = DEFAULT_MIN_DEPTH,
) -> Tensor:
    """Weighted mean absolute residual in pixels, ``sum(w |r|) / sum(w)`` over the edges that
    :func:`bundle_adjust` would use (0 when there are none). ``weight`` defaults to ones."""
    if weight is None:
        weight = torch.ones_like(target)
    r, w, _ = linearize(
        poses_cw, patch_xy, inv_depth, intrinsics, ii, jj, kk, target, weight,
        max_residual=max_residual, min_depth=min_depth, jacobian=False,
    )
    return (w * r.abs()).sum() / w.sum().clamp_min(torch.finfo(w.dtype).tiny)
