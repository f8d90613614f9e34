"""The optical flow that ground-truth poses and depth imply (the flow targets of training).

A pixel p of frame i with depth z goes to  pi(K, T_j^-1 T_i (z K^-1 p~))  in frame j. Pixels without depth
or landing behind camera j are invalid. Occlusion is not known from one depth map; `occlusion_tol` compares
the reprojected depth with frame j's depth map when one is given.
"""
from __future__ import annotations

import torch
from torch import Tensor

MIN_DEPTH = 1e-3  # metres; closer than this a point counts as behind the camera


def induced_flow(xy: Tensor, depth: Tensor, T_i_wc: Tensor, T_j_wc: Tensor, K: Tensor,
                 depth_j: Tensor | None = None, occlusion_tol: float = 0.05) -> tuple[Tensor, Tensor]:
    """Where pixels `xy` (N,2) of frame i with depths `depth` (N,) land in frame j: (N,2) pixels, (N,) valid.

    The poses are T_wc (4,4) shared by all pixels, or (N,4,4), one pair per pixel.

    With `depth_j` (H,W), a point whose depth in j disagrees with the map by more than `occlusion_tol`
    (relative) at the landing pixel is marked invalid (occluded or leaving the image).
    """
    fx, fy, cx, cy = K.unbind(-1)
    rays = torch.stack([(xy[:, 0] - cx) / fx, (xy[:, 1] - cy) / fy, torch.ones_like(depth)], dim=-1)
    X_i = rays * depth[:, None]
    T_ji = torch.linalg.inv(T_j_wc) @ T_i_wc
    X_j = (T_ji[..., :3, :3] @ X_i[..., None])[..., 0] + T_ji[..., :3, 3]  # poses (4,4) or one per point
    z = X_j[:, 2]
    valid = (depth > 0) & (z > MIN_DEPTH)
    zs = torch.where(valid, z, torch.ones_like(z))
    uv = torch.stack([fx * X_j[:, 0] / zs + cx, fy * X_j[:, 1] / zs + cy], dim=-1)
    if depth_j is not None:
        H, W = depth_j.shape
        u, v = uv[:, 0].round().long(), uv[:, 1].round().long()
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        d_map = torch.zeros_like(z)
        d_map[inside] = depth_j[v[inside], u[inside]]
        valid &= inside & (d_map > 0) & ((d_map - z).abs() <= occlusion_tol * z)
    return uv, valid
