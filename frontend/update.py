"""The update operator of DPVO / DINO-VO: per edge, a flow correction and a confidence weight.

Every edge (patch k hosted by frame i, seen in target frame j) carries a hidden state. One application:

    net += context(k) + corr-MLP(correlation)          (882 -> 384 -> 384, LayerNorm)
    net  = LayerNorm(net)
    net += c1(net of the previous edge of patch k)     (the edge of k to the next-lower target frame)
    net += c2(net of the next edge of patch k)         (... next-higher target frame)
    net += SoftAgg over the edges of patch k
    net += SoftAgg over the edges of the frame pair (i, j)
    net  = two gated residual blocks with LayerNorms
    delta  = Linear(ReLU(net)) (E, 2);  weight = sigmoid(Linear(ReLU(net))) (E, 2)

The module tree and parameter names mirror DPVO's `Update` (dpvo/net.py, dpvo/blocks.py) exactly, so that
the `update.*` entries of the official `dpvo.pth` load by their key names (its extra `update.lmbda` is
dropped by the loader). Pure torch: the scatter operations of torch_scatter are done with index_add /
scatter_reduce, so the operator runs on any device. Inputs are unbatched: (E, dim) over all edges.
"""
from __future__ import annotations

import torch
import torch.nn as nn
from torch import Tensor

LN_EPS = 1e-3  # DPVO's LayerNorm epsilon (part of the trained model)
CORR_RADIUS = 3
CORR_LEVELS = 2
GRAD_CLIP = 0.01  # DPVO clamps the gradient reaching the heads to [-0.01, 0.01]


def corr_features(patch_size: int) -> int:
    """Correlation values per edge: (2r+1)^2 offsets x P*P patch pixels x levels (882 for P = 3)."""
    return CORR_LEVELS * (2 * CORR_RADIUS + 1) ** 2 * patch_size * patch_size


class _GradClip(torch.autograd.Function):
    """Identity forward; backward zeroes NaNs and clamps the gradient (DPVO's GradClip)."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # type: ignore[override]
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        grad = torch.where(torch.isnan(grad), torch.zeros_like(grad), grad)
        return grad.clamp(-GRAD_CLIP, GRAD_CLIP)


class GradientClip(nn.Module):
    def forward(self, x: Tensor) -> Tensor:
        return _GradClip.apply(x)


class GatedResidual(nn.Module):
    """x + sigmoid(gate(x)) * res(x)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gate = nn.Sequential(nn.Linear(dim, dim), nn.Sigmoid())
        self.res = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.gate(x) * self.res(x)


def group_index(key: Tensor) -> tuple[Tensor, int]:
    """Dense group id (E,) of each element of `key` and the number of groups."""
    uniq, inverse = torch.unique(key, return_inverse=True)
    return inverse, int(uniq.numel())


def scatter_softmax(x: Tensor, group: Tensor, groups: int) -> Tensor:
    """Softmax of `x` (E, C) over the rows sharing a group, per channel."""
    # the per-group maximum is subtracted for stability; it cancels in the ratio
    peak = torch.full((groups, x.shape[1]), float("-inf"), dtype=x.dtype, device=x.device)
    peak = peak.scatter_reduce(0, group[:, None].expand_as(x), x, reduce="amax", include_self=True)
    e = torch.exp(x - peak[group])
    total = torch.zeros((groups, x.shape[1]), dtype=x.dtype, device=x.device).index_add(0, group, e)
    return e / total[group]


class SoftAgg(nn.Module):
    """Soft aggregation over groups of edges: h(sum softmax(g(x)) * f(x)), broadcast back to the edges."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.f = nn.Linear(dim, dim)
        self.g = nn.Linear(dim, dim)
        self.h = nn.Linear(dim, dim)

    def forward(self, x: Tensor, key: Tensor) -> Tensor:
        group, groups = group_index(key)
        w = scatter_softmax(self.g(x), group, groups)
        fx = self.f(x) * w
        y = torch.zeros((groups, x.shape[1]), dtype=fx.dtype, device=x.device).index_add(0, group, fx)
        return self.h(y)[group]


def pair_key(ii: Tensor, jj: Tensor) -> Tensor:
    """One integer per (host, target) frame pair (DPVO's ii * 12345 + jj, without its range limit)."""
    if jj.numel() == 0:
        return ii
    j0 = jj.min()
    return ii * (int(jj.max() - j0) + 1) + (jj - j0)


def track_neighbours(kk: Tensor, jj: Tensor) -> tuple[Tensor, Tensor]:
    """For each edge, the edge of the same patch with the next-lower / next-higher target frame (-1: none).

    DPVO's `fastba.neighbors`: the edges of a patch form a chain ordered by target frame.
    """
    E = kk.numel()
    if E == 0:
        empty = torch.zeros(0, dtype=torch.long, device=kk.device)
        return empty, empty
    order = torch.argsort(pair_key(kk, jj), stable=True)
    ks = kk[order]
    same_prev = torch.zeros(E, dtype=torch.bool, device=kk.device)
    same_prev[1:] = ks[1:] == ks[:-1]
    prev_sorted = torch.where(same_prev, torch.roll(order, 1), torch.full_like(order, -1))
    same_next = torch.zeros(E, dtype=torch.bool, device=kk.device)
    same_next[:-1] = ks[:-1] == ks[1:]
    next_sorted = torch.where(same_next, torch.roll(order, -1), torch.full_like(order, -1))
    ix = torch.empty_like(order).scatter_(0, order, prev_sorted)
    jx = torch.empty_like(order).scatter_(0, order, next_sorted)
    return ix, jx


class UpdateOperator(nn.Module):
    """DPVO's `Update` (same module tree and parameter names), batched over all edges of the window."""

    def __init__(self, dim: int = 384, patch_size: int = 3) -> None:
        super().__init__()
        self.dim = dim
        self.patch_size = patch_size
        self.c1 = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim))
        self.c2 = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim))
        self.norm = nn.LayerNorm(dim, eps=LN_EPS)
        self.agg_kk = SoftAgg(dim)
        self.agg_ij = SoftAgg(dim)
        self.gru = nn.Sequential(nn.LayerNorm(dim, eps=LN_EPS), GatedResidual(dim),
                                 nn.LayerNorm(dim, eps=LN_EPS), GatedResidual(dim))
        self.corr = nn.Sequential(
            nn.Linear(corr_features(patch_size), dim), nn.ReLU(), nn.Linear(dim, dim),
            nn.LayerNorm(dim, eps=LN_EPS), nn.ReLU(), nn.Linear(dim, dim))
        self.d = nn.Sequential(nn.ReLU(), nn.Linear(dim, 2), GradientClip())
        self.w = nn.Sequential(nn.ReLU(), nn.Linear(dim, 2), GradientClip(), nn.Sigmoid())

    def forward(self, net: Tensor, inp: Tensor, corr: Tensor, ii: Tensor, jj: Tensor,
                kk: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """One update of all edges.

        Args:
            net: (E, dim) hidden state of each edge (zeros for a new edge).
            inp: (E, dim) context features of each edge's patch.
            corr: (E, corr_features(P)) correlation values (see `frontend.correlation`).
            ii, jj, kk: (E,) host frame, target frame, patch of each edge (any integer ids).
        Returns:
            the new hidden state (E, dim), delta (E, 2) flow correction in feature-map pixels and
            weight (E, 2) in (0, 1).
        """
        if not (net.shape[0] == inp.shape[0] == corr.shape[0] == ii.numel() == jj.numel() == kk.numel()):
            raise ValueError(f"update operator: edge counts differ (net {net.shape[0]}, inp {inp.shape[0]}, "
                             f"corr {corr.shape[0]}, ii/jj/kk {ii.numel()}/{jj.numel()}/{kk.numel()})")
        net = net + inp + self.corr(corr)
        net = self.norm(net)

        ix, jx = track_neighbours(kk, jj)
        mask_ix = (ix >= 0).to(net.dtype)[:, None]
        mask_jx = (jx >= 0).to(net.dtype)[:, None]
        net = net + self.c1(mask_ix * net[ix.clamp(min=0)])
        net = net + self.c2(mask_jx * net[jx.clamp(min=0)])

        net = net + self.agg_kk(net, kk)
        net = net + self.agg_ij(net, pair_key(ii, jj))

        net = self.gru(net)
        return net, self.d(net), self.w(net)
