"""The adaptive patch selector of DINO-VO (cell maxima of a prior weight map, top N), shared by every frontend.

Coordinates returned are pixels of the full-resolution image: the map is at 1/`stride` resolution and a
map cell (u, v) covers image pixels [stride*u, stride*(u+1)), so its centre is stride*u + (stride-1)/2.
"""
from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

SelectorMode = Literal["adaptive", "random", "grid"]


def cell_maxima(prior: torch.Tensor, cell: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Each n x n cell's maximum of `prior` (h, w): (scores (C,), flat indices into the map (C,)).

    Cells at the right/bottom border that do not fit whole are padded with -inf, so every map pixel
    belongs to exactly one cell.
    """
    h, w = prior.shape
    ph, pw = (-h) % cell, (-w) % cell
    padded = F.pad(prior[None, None], (0, pw, 0, ph), value=float("-inf"))
    scores, idx = F.max_pool2d(padded, cell, stride=cell, return_indices=True)
    scores, idx = scores.flatten(), idx.flatten()
    # max_pool2d's indices address the padded map: convert to (row, col) of the unpadded one
    row, col = idx // (w + pw), idx % (w + pw)
    return scores, row * w + col


def cell_count(h: int, w: int, cell: int) -> int:
    """Cells of `cell` x `cell` pixels on an h x w map (border cells that do not fit whole count): the most
    patches the adaptive selector can give a frame, one per cell."""
    return -(-int(h) // int(cell)) * -(-int(w) // int(cell))


def capacity_shortfall(h: int, w: int, cell: int, num: int) -> str | None:
    """Why the adaptive selector cannot give `num` patches on an h x w map, or None when it can."""
    cells = cell_count(h, w, cell)
    if cells >= num:
        return None
    return (f"the adaptive selector's {cell}-pixel cells on the {w}x{h} map are {cells}: at most {cells} patches "
            f"a frame, not the {num} of frontend.patches_per_frame (a smaller frontend.selector_cell gives more)")


def select_patches(
    prior: torch.Tensor,
    num: int,
    cell: int,
    mode: SelectorMode = "adaptive",
    stride: int = 4,
    valid: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Pick up to `num` patch centres (num, 2) as (x, y) full-resolution pixels, best first.

    adaptive (inference): W' = prior * [valid]; cell maxima; sorted; top `num` with a positive score.
    grid (training): one uniformly random valid pixel in each cell, `num` of those cells drawn at random.
    random (DPVO): uniformly random valid pixels.
    """
    h, w = prior.shape
    mask = torch.ones_like(prior, dtype=torch.bool) if valid is None else valid.bool()
    if mode == "adaptive":
        weighted = torch.where(mask, prior, torch.zeros_like(prior))
        scores, flat = cell_maxima(weighted, cell)
        keep = scores > 0
        scores, flat = scores[keep], flat[keep]
        order = torch.argsort(scores, descending=True, stable=True)[:num]
        flat = flat[order]
    elif mode == "random":
        candidates = torch.nonzero(mask.flatten()).flatten()
        perm = torch.randperm(candidates.numel(), generator=generator)[:num]
        flat = candidates[perm]
    elif mode == "grid":
        # i.i.d. uniform scores on the valid pixels: each cell's maximum is a uniformly random valid pixel
        # of that cell (cells without one offer nothing)
        noise = torch.rand(prior.shape, generator=generator, dtype=torch.float32) + 1.0
        scores, flat = cell_maxima(torch.where(mask, noise, torch.zeros_like(noise)), cell)
        flat = flat[scores > 0]
        perm = torch.randperm(flat.numel(), generator=generator)[:num]
        flat = flat[perm]
    else:
        raise ValueError(f"unknown selector mode '{mode}' (adaptive | grid | random)")
    row, col = flat // w, flat % w
    offset = (stride - 1) / 2.0
    return torch.stack([col * stride + offset, row * stride + offset], dim=-1).to(torch.float32)
