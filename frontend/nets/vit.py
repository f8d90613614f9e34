"""DINOv2 vision transformer in plain torch, with the parameter names of Depth Anything v2's `pretrained.*`.

Only what inference and fine-tuning need: patch embedding, class token, learned position embedding for the
518 / 14 = 37 x 37 pretraining grid (interpolated bicubically to the input's grid, as DINOv2 does), pre-norm
blocks with LayerScale, and `intermediate_layers`, which returns chosen blocks' outputs after the final norm,
split into patch tokens and the class token (what the DPT head of Depth Anything v2 consumes).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

LAYER_NORM_EPS = 1e-6
# DINOv2 adds this to the target grid before computing the interpolation scale (a float-rounding guard);
# keeping it reproduces the official position embeddings exactly.
POS_INTERP_OFFSET = 0.1
MLP_RATIO = 4
INIT_STD = 0.02


class PatchEmbed(nn.Module):
    """Non-overlapping patch x patch convolution, tokens out as (B, N, C)."""

    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"embed dim {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_value: float = 1.0) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init_value))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Block(nn.Module):
    """Pre-norm transformer block: x + ls1(attn(norm1 x)), then x + ls2(mlp(norm2 x))."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.mlp = Mlp(dim, MLP_RATIO * dim)
        self.ls2 = LayerScale(dim)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoViT(nn.Module):
    """DINOv2 ViT. ViT-S/14 of Depth Anything v2: embed 384, depth 12, heads 6, patch 14, pos grid 37."""

    def __init__(self, embed_dim: int = 384, depth: int = 12, num_heads: int = 6, patch_size: int = 14,
                 pos_grid: int = 37) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.patch_size = patch_size
        self.pos_grid = pos_grid
        self.patch_embed = PatchEmbed(patch_size, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, pos_grid * pos_grid + 1, embed_dim))
        # unused at inference; kept so the official state dict loads key for key
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))
        self.blocks = nn.ModuleList(Block(embed_dim, num_heads) for _ in range(depth))
        self.norm = nn.LayerNorm(embed_dim, eps=LAYER_NORM_EPS)
        self._init_weights()

    def _init_weights(self) -> None:
        # DINOv2's init (normal, std 0.02, cut at 2 std); clipped rather than resampled at the cut, because
        # torch's trunc_normal_ is slow on the CPU and the difference is irrelevant for training from scratch
        with torch.no_grad():
            for w in [self.pos_embed] + [m.weight for m in self.modules() if isinstance(m, nn.Linear)]:
                w.normal_(0.0, INIT_STD).clamp_(-2 * INIT_STD, 2 * INIT_STD)
            for m in self.modules():
                if isinstance(m, nn.Linear):
                    m.bias.zero_()
            self.cls_token.normal_(0.0, 1e-6)

    def _pos_embed(self, grid_h: int, grid_w: int, dtype: torch.dtype) -> Tensor:
        if grid_h == grid_w == self.pos_grid:
            return self.pos_embed.to(dtype)
        pos = self.pos_embed.float()
        cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
        patch_pos = patch_pos.reshape(1, self.pos_grid, self.pos_grid, -1).permute(0, 3, 1, 2)
        scale = ((grid_h + POS_INTERP_OFFSET) / self.pos_grid, (grid_w + POS_INTERP_OFFSET) / self.pos_grid)
        patch_pos = F.interpolate(patch_pos, scale_factor=scale, mode="bicubic", antialias=False)
        if patch_pos.shape[-2:] != (grid_h, grid_w):  # cannot happen with the offset; guard anyway
            raise RuntimeError(f"position embedding resized to {tuple(patch_pos.shape[-2:])}, "
                               f"expected {(grid_h, grid_w)}")
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, -1)
        return torch.cat([cls_pos, patch_pos], dim=1).to(dtype)

    def tokens(self, x: Tensor) -> Tensor:
        """(B, 3, H, W) normalised image, H and W multiples of the patch size -> (B, 1 + N, C)."""
        h, w = x.shape[-2:]
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"ViT input {h}x{w} is not a multiple of the patch size {self.patch_size}")
        t = self.patch_embed(x)
        t = torch.cat([self.cls_token.expand(t.shape[0], -1, -1).to(t.dtype), t], dim=1)
        return t + self._pos_embed(h // self.patch_size, w // self.patch_size, t.dtype)

    def intermediate_layers(self, x: Tensor, layers: Sequence[int]) -> list[tuple[Tensor, Tensor]]:
        """For each block index in `layers`: (patch tokens (B, N, C), class token (B, C)), after `norm`."""
        wanted = set(layers)
        if not wanted or max(wanted) >= len(self.blocks) or min(wanted) < 0:
            raise ValueError(f"layers {list(layers)} out of range for {len(self.blocks)} blocks")
        t = self.tokens(x)
        out: dict[int, Tensor] = {}
        for i, blk in enumerate(self.blocks):
            t = blk(t)
            if i in wanted:
                out[i] = self.norm(t)
            if len(out) == len(wanted):
                break  # later blocks would be computed for nothing
        return [(out[i][:, 1:], out[i][:, 0]) for i in layers]


def grid_multiple(size: int, patch: int) -> int:
    """The multiple of `patch` nearest to `size` (at least one patch)."""
    return max(patch, int(math.floor(size / patch + 0.5)) * patch)
