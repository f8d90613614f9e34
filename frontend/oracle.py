"""A ground-truth stand-in for the update operator: the flow correction that moves every edge's target onto
its true pixel (from a synthetic world's depth and poses), weight 1 where the truth exists.

With it, what is left of the learned frontend is its geometry (patch reprojection at 1/4 resolution, motion
probe, window bundle adjustment, keyframe removal, non-keyframe poses): tests and benchmarks use it to
check that geometry and to measure what a preset's smaller graph costs in accuracy, independently of
training. `install_oracle(frontend, frames)` swaps it in.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dinovo_slam.types import Frame

from .geometry_np import inv_pose, project_patches
from .learned import PIXEL_OFFSET, STRIDE, LearnedFrontend

MIN_DEPTH = 0.1  # a true point closer than this to the target camera gives no target


class OracleUpdate(nn.Module):
    def __init__(self, frontend: LearnedFrontend, frames: dict[int, Frame]) -> None:
        super().__init__()
        self.frontend = [frontend]  # a list: the frontend is not a submodule
        self.frames = frames

    def forward(self, net, inp, corr, host, target, patch):
        fe = self.frontend[0]
        g = fe.graph
        host, target, patch = (t.cpu().numpy() for t in (host, target, patch))
        rows = g.rows(patch)
        delta, weight = np.zeros((host.size, 2)), np.zeros((host.size, 2))
        for h in np.unique(host):
            fh = self.frames[int(h)]
            if fh.depth is None or fh.pose_wc is None:
                raise ValueError(f"frame {h}: the oracle needs ground-truth depth and pose")
            for t in np.unique(target[host == h]):
                e = np.flatnonzero((host == h) & (target == t))
                ft = self.frames[int(t)]
                xy, invd = g.p_xy[rows[e]], g.p_invd[rows[e]]
                # the estimate's current reprojection (the motion probe's target has no pose yet: no motion)
                current, _ = project_patches(g.pose_cw[h], g.pose_cw.get(t, g.pose_cw[h]), xy, invd, fe.K)
                full = STRIDE * xy + PIXEL_OFFSET
                ix = np.clip(np.round(full).astype(int), 0, [fh.depth.shape[1] - 1, fh.depth.shape[0] - 1])
                d = fh.depth[ix[:, 1], ix[:, 0]]
                K = fh.intrinsics
                ray = np.stack([(full[:, 0] - K.cx) / K.fx, (full[:, 1] - K.cy) / K.fy, np.ones(len(e))], 1)
                X = np.c_[d[:, None] * ray, np.ones(len(e))]
                Xt = (inv_pose(ft.pose_wc) @ fh.pose_wc @ X.T).T
                ok = (d > 0) & (Xt[:, 2] > MIN_DEPTH)
                z = np.where(ok, Xt[:, 2], 1.0)
                px = np.stack([K.fx * Xt[:, 0] / z + K.cx, K.fy * Xt[:, 1] / z + K.cy], 1)
                delta[e[ok]] = (px[ok] - PIXEL_OFFSET) / STRIDE - current[ok]
                weight[e[ok]] = 1.0
        return net, self._tensor(delta, net), self._tensor(weight, net)

    @staticmethod
    def _tensor(a: np.ndarray, like: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(a, dtype=torch.float32, device=like.device)


def install_oracle(frontend: LearnedFrontend, frames: dict[int, Frame], skip_correlation: bool = True) -> None:
    """Replace the frontend's update operator by the oracle (and skip the correlation it would ignore)."""
    frontend.net.update = OracleUpdate(frontend, frames)
    if skip_correlation:
        frontend._correlate = lambda coords, jj_frames, kk: coords.new_zeros((coords.shape[0], 0))
