"""How well a network's matching features find true correspondences, before any update operator reads them.

For points of a clip's first frame (every 1/4-resolution pixel with depth, away from the border) the true
correspondence in a later frame follows from the ground-truth poses and depth (`flow_gt.induced_flow`). A
feature map "finds" it when the dot product of the point's feature with the target map, over a
(2r+1)^2 window centred on the true pixel, is largest within one pixel of the centre: the hit rate. Chance is
9 / (2r+1)^2. The correlation the update operator reads is this dot product, so a hit rate near chance
means the operator has nothing to correct from (RESULTS.md, fifteenth round: 1.5 % against 57 % for the raw
image's 3x3 patches).
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .clips import Clip
from .flow_gt import induced_flow

STRIDE = 4
WINDOW_RADIUS = 6


def chance_rate(radius: int = WINDOW_RADIUS) -> float:
    return 9.0 / (2 * radius + 1) ** 2


def image_patch_features(images: Tensor) -> Tensor:
    """A hand-made reference: the image at 1/4 resolution, each pixel's 3x3 RGB neighbourhood (27 values),
    zero-mean and unit-norm. (T, 3, H, W) 0..255 -> (T, 27, H/4, W/4)."""
    im = F.avg_pool2d(images.float(), STRIDE)
    T, _, h, w = im.shape
    f = F.unfold(im, 3, padding=1).reshape(T, 27, h, w)
    f = f - f.mean(1, keepdim=True)
    return f / f.norm(dim=1, keepdim=True).clamp(min=1e-6)


def hit_rates(features: Callable[[Tensor], Tensor], clips: Sequence[Clip], gaps: Sequence[int] = (1, 2, 3),
              radius: int = WINDOW_RADIUS) -> dict[int, float]:
    """Mean hit rate per frame gap over `clips`; `features` maps a clip's images to (T, C, H/4, W/4)."""
    hits: dict[int, list[float]] = {g: [] for g in gaps}
    for clip in clips:
        with torch.no_grad():
            f = features(clip.images).float()
        T, _, h, w = f.shape
        K = clip.intrinsics.double()
        depths, wc = clip.depths.double(), clip.poses_wc.double()
        ys, xs = torch.meshgrid(torch.arange(radius, h - radius), torch.arange(radius, w - radius), indexing="ij")
        xy = torch.stack([xs.flatten(), ys.flatten()], 1).double()
        full = (xy + 0.5) * STRIDE - 0.5
        d = depths[0, full[:, 1].long(), full[:, 0].long()]
        for gap in gaps:
            if gap >= T:
                continue
            n = len(xy)
            gt, ok = induced_flow(full, d, wc[0].expand(n, 4, 4), wc[gap].expand(n, 4, 4), K)
            g = ((gt + 0.5) / STRIDE - 0.5).round().long()
            ok &= (d > 0) & (g[:, 0] >= radius) & (g[:, 0] < w - radius) & (g[:, 1] >= radius) & \
                (g[:, 1] < h - radius)
            if not bool(ok.any()):
                continue
            src = f[0][:, xy[ok, 1].long(), xy[ok, 0].long()].T  # (n, C)
            off = torch.arange(-radius, radius + 1)
            oy, ox = torch.meshgrid(off, off, indexing="ij")
            X, Y = g[ok, 0, None] + ox.flatten(), g[ok, 1, None] + oy.flatten()
            scores = (f[gap][:, Y, X].permute(1, 2, 0) * src[:, None]).sum(-1)  # (n, window)
            best = scores.argmax(1)
            near = (ox.flatten()[best].abs() <= 1) & (oy.flatten()[best].abs() <= 1)
            hits[gap].append(float(near.float().mean()))
    return {g: float(np.mean(v)) if v else float("nan") for g, v in hits.items()}


def network_features(net: torch.nn.Module) -> Callable[[Tensor], Tensor]:
    """The matching map of a learned frontend network (eval mode, no gradients)."""
    def run(images: Tensor) -> Tensor:
        was = net.training
        net.eval()
        try:
            with torch.no_grad():
                return net.extract(images).fmap
        finally:
            net.train(was)
    return run
