"""Local correlation of patch features against target feature maps (DPVO's CorrBlock, pure torch).

For an edge (patch k -> target frame j) every pixel (a, b) of the P x P patch has a reprojected position
(x, y) in frame j's matching map. Its correlation at offset (ox, oy), |ox|, |oy| <= radius, is the dot
product of the patch pixel's feature with frame j's feature bilinearly sampled at (x + ox, y + oy), where
samples outside the map count as zero features. This is done at two levels: the 1/4-resolution map and
its 4 x 4 average-pooled copy, at coordinates divided by 4 (DPVO's convention, part of the trained
model).

Layout of the (E, 2 * 49 * P * P) result (DPVO's, which its trained weights expect):
index = ((((ox_i * 7 + oy_i) * P + a) * P + b) * levels + level), ox_i = ox + radius (x offset first!).

Like DPVO's kernel, the dot products are taken at the (2r+2)^2 integer pixels around floor(x, y) and
interpolated bilinearly afterwards (the same numbers as sampling first, with less work); the windows of
one edge's patch pixels are cut from one shared region (see `_level_corr`).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

RADIUS = 3
LEVELS = (1, 4)
CHUNK_BYTES = 8 * 2**20  # gathered target features per chunk of edges (small: stays in cache)
REGION_MARGIN = 2  # pixels a patch pixel's window may shift against the centre's within the shared region
OFF_MAP = 1e4  # where non-finite coordinates are sent (far outside any map)


def pyramid(fmap: Tensor, levels: tuple[int, ...] = LEVELS) -> list[Tensor]:
    """The matching map (N, C, h, w) at every level (average pooling by the level's factor)."""
    return [fmap if s == 1 else F.avg_pool2d(fmap, s, s) for s in levels]


def patch_features(fmap: Tensor, frame: Tensor, xy: Tensor, patch_size: int = 3) -> Tensor:
    """The P x P features (M, C, P, P) around integer centres `xy` (M, 2) = (x, y) of maps fmap[frame].

    Pixels outside the map are zero.
    """
    N, C, h, w = fmap.shape
    r = patch_size // 2
    d = torch.arange(-r, patch_size - r, device=fmap.device)
    x = xy[:, 0].long()[:, None, None] + d[None, None, :]
    y = xy[:, 1].long()[:, None, None] + d[None, :, None]
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    flat = (frame.long()[:, None, None] * h + y.clamp(0, h - 1)) * w + x.clamp(0, w - 1)
    table = fmap.permute(0, 2, 3, 1).reshape(N * h * w, C)
    out = table[flat.reshape(-1)].reshape(*flat.shape, C) * inside[..., None].to(fmap.dtype)
    return out.permute(0, 3, 1, 2).contiguous()


def _bilinear(c: Tensor, frac: Tensor) -> Tensor:
    """(E, P, P, D, D) integer-pixel correlations [.., y, x] -> (E, x, y, P, P) at the fractional positions."""
    fx, fy = frac[..., 0, None, None], frac[..., 1, None, None]  # (E, P, P, 1, 1)
    cx = torch.lerp(c[..., :-1], c[..., 1:], fx)  # along x, then along y (separable)
    out = torch.lerp(cx[..., :-1, :], cx[..., 1:, :], fy)  # (E, P, P, y, x)
    return out.permute(0, 4, 3, 1, 2)


def _level_corr_exact(gmap: Tensor, table: Tensor, h: int, w: int, coords: Tensor, jj: Tensor,
                      radius: int) -> Tensor:
    """One level, every patch pixel's (2r+2)^2 window gathered on its own (any reprojection shape)."""
    E, P = coords.shape[0], coords.shape[1]
    D = 2 * radius + 2
    floor = coords.floor()
    d = torch.arange(-radius, radius + 2, device=coords.device)
    x = floor[..., 0].long()[..., None, None] + d[None, None, None, None, :]  # (E, P, P, 1, D)
    y = floor[..., 1].long()[..., None, None] + d[None, None, None, :, None]  # (E, P, P, D, 1)
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)  # (E, P, P, D, D) [.., y, x]
    flat = (jj[:, None, None, None, None] * h + y.clamp(0, h - 1)) * w + x.clamp(0, w - 1)
    feats = table.index_select(0, flat.reshape(-1)).reshape(E * P * P, D * D, -1)  # (E P P, D D, C)
    g = gmap.permute(0, 2, 3, 1).reshape(E * P * P, -1, 1)  # (E P P, C, 1)
    c = torch.bmm(feats, g).reshape(E, P, P, D, D) * inside.to(gmap.dtype)
    return _bilinear(c, (coords - floor).to(gmap.dtype))


def _level_corr(gmap: Tensor, table: Tensor, h: int, w: int, coords: Tensor, jj: Tensor, radius: int,
                margin: int = REGION_MARGIN, zero_row: int | None = None) -> Tensor:
    """Correlation (E, 2r+1 (x), 2r+1 (y), P, P) at one level; `table` is the level's maps (N*h*w, C).

    The patch pixels of an edge land close together, so one (2r+2+2m)^2 region around the centre pixel
    holds every pixel's window: it is gathered once per edge and correlated with all P*P patch pixels in
    one matrix product, a quarter of the memory traffic of gathering each window. Edges whose pixels
    spread further (a strong zoom) are done window by window.
    """
    E, P = coords.shape[0], coords.shape[1]
    D, W, c0 = 2 * radius + 2, 2 * radius + 2 + 2 * margin, P // 2
    floor = coords.floor()
    fc = floor[:, c0, c0].long()  # (E, 2) centre pixel
    rel = (floor.long() - fc[:, None, None]) + margin  # each pixel's window start inside the region
    fits = ((rel >= 0) & (rel <= 2 * margin)).reshape(E, -1).all(-1)
    o = torch.arange(W, device=coords.device)
    x = fc[:, 0, None] - radius - margin + o  # (E, W)
    y = fc[:, 1, None] - radius - margin + o
    inside = ((y >= 0) & (y < h))[:, :, None] & ((x >= 0) & (x < w))[:, None, :]  # (E, W (y), W (x))
    flat = (jj[:, None, None] * h + y.clamp(0, h - 1)[:, :, None]) * w + x.clamp(0, w - 1)[:, None, :]
    if zero_row is not None:  # off-map samples read a row of zeros: no mask to apply afterwards
        flat = torch.where(inside, flat, torch.full_like(flat, zero_row))
    feats = table.index_select(0, flat.reshape(-1)).reshape(E, W * W, -1)  # (E, W W, C)
    corr = torch.bmm(feats, gmap.reshape(E, gmap.shape[1], P * P))  # (E, W W, P P)
    if zero_row is None:
        corr = corr * inside.reshape(E, W * W, 1).to(corr.dtype)
    corr = corr.transpose(1, 2)  # (E, P P, W W)
    d = torch.arange(D, device=coords.device)
    rel = rel.clamp(0, 2 * margin)
    idx = (rel[..., 1, None, None] + d[:, None]) * W + rel[..., 0, None, None] + d[None, :]  # (E, P, P, D, D)
    c = torch.gather(corr, 2, idx.reshape(E, P * P, D * D)).reshape(E, P, P, D, D)
    out = _bilinear(c, (coords - floor).to(gmap.dtype))
    if not bool(fits.all()):
        spread = torch.nonzero(~fits).flatten()
        out = out.index_copy(0, spread, _level_corr_exact(gmap[spread], table, h, w, coords[spread],
                                                          jj[spread], radius))
    return out


def correlation(gmap: Tensor, maps: list[Tensor], coords: Tensor, jj: Tensor, radius: int = RADIUS,
                levels: tuple[int, ...] = LEVELS, chunk_bytes: int = CHUNK_BYTES,
                channels_last: bool = False, zero_slot: int | None = None) -> Tensor:
    """Correlation features (E, len(levels) * (2r+1)^2 * P * P) of every edge.

    Args:
        gmap: (E, C, P, P) features of each edge's patch (row a, column b).
        maps: per level, the target maps (N, C, h_l, w_l) (see `pyramid`), or (N, h_l, w_l, C) contiguous
            with `channels_last` (no copy: what a frontend keeps for many calls).
        zero_slot: index of a map that is all zeros, if there is one (saves masking off-map samples).
        coords: (E, P, P, 2) reprojected (x, y) of each patch pixel in its target, level-1 pixels.
        jj: (E,) index of each edge's target map in `maps`.
    """
    E, C, P = gmap.shape[0], gmap.shape[1], gmap.shape[2]
    per_edge = (2 * radius + 2 + 2 * REGION_MARGIN) ** 2 * C * gmap.element_size()  # its gathered region
    step = max(1, chunk_bytes // max(per_edge, 1))
    if channels_last:
        tables = [(m.reshape(-1, C).to(gmap.dtype), m.shape[1], m.shape[2]) for m in maps]
    else:
        tables = [(m.permute(0, 2, 3, 1).reshape(-1, C).to(gmap.dtype), m.shape[2], m.shape[3]) for m in maps]
    # a point behind the camera or at infinity has no position: it correlates with nothing (zeros)
    coords = torch.nan_to_num(coords, nan=OFF_MAP, posinf=OFF_MAP, neginf=OFF_MAP).clamp(-OFF_MAP, OFF_MAP)
    out = []
    jj = jj.long()
    for s in range(0, E, step):
        e = slice(s, s + step)
        per_level = [_level_corr(gmap[e], t, h, w, coords[e] / lv, jj[e], radius,
                                 zero_row=None if zero_slot is None else zero_slot * h * w)
                     for (t, h, w), lv in zip(tables, levels)]
        out.append(torch.stack(per_level, dim=-1).reshape(per_level[0].shape[0], -1))
    if not out:
        return gmap.new_zeros((0, len(levels) * (2 * radius + 1) ** 2 * P * P))
    return torch.cat(out, dim=0)
