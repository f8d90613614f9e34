"""The multi-task extractor of DINO-VO: a DINOv2 ViT, shared DPT reassemble layers, four fusion heads.

Outputs, all at exactly (H/4, W/4) of the input image: matching features (128-d), context features (384-d),
relative inverse depth (ReLU, > 0 where valid) and the prior weight map (sigmoid). Input sizes that are not
multiples of the ViT patch (14) are handled by resizing the normalised image bilinearly to the nearest multiple
for the ViT only; every head output is brought back to H/4 x W/4 of the original image, so the feature grid
matches the intrinsics the frontend divides by 4 (the resize changes where the ViT samples, not the geometry).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .dpt import DEPTH_HEAD_HIDDEN, FusionHead, Reassemble
from .vit import DinoViT, grid_multiple

if TYPE_CHECKING:
    from .model import NetConfig

# Depth Anything v2 normalises RGB in 0..1 with the ImageNet statistics.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
FEATURE_STRIDE = 4


@dataclass
class FeatureMaps:
    fmap: Tensor            # (B, 128, H/4, W/4) matching features
    cmap: Tensor            # (B, 384, H/4, W/4) context features
    idepth: Tensor | None   # (B, 1, H/4, W/4) relative inverse depth (> 0 where valid); None for DPVO encoders
    prior: Tensor | None    # (B, 1, H/4, W/4) prior weight in (0, 1); None for DPVO encoders


@dataclass
class Encoded:
    """The backbone's part of a forward pass (split out so benchmarks can time backbone and heads apart)."""
    tokens: list[Tensor]          # four (B, N, C) patch-token maps
    grid: tuple[int, int]         # ViT patch grid (rows, cols)
    vit_size: tuple[int, int]     # the size the ViT saw (multiples of 14)
    out_size: tuple[int, int]     # (H/4, W/4) of the original image
    image: Tensor | None = None   # the normalised image, kept for the image stem (ImageStem) when there is one


def check_image_size(images: Tensor) -> tuple[int, int]:
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"expected images (B, 3, H, W), got {tuple(images.shape)}")
    h, w = images.shape[-2:]
    if h % FEATURE_STRIDE or w % FEATURE_STRIDE:
        raise ValueError(f"image size {h}x{w} is not a multiple of {FEATURE_STRIDE}")
    return h, w


class ImageStem(nn.Module):
    """Three convolutions from the normalised image to 1/4 resolution, added (through 1x1 projections that start
    at zero, so a network it is added to starts unchanged) to the matching and context maps.

    Not in the paper: its DINOv2 features come pretrained. A small ViT trained from scratch on this CPU, whose
    tokens are 14 pixels wide, did not learn matching features that localise at 4 pixels: the true match was
    the best correlation of a 13x13 window for 1.5 % of points (chance 5.3 %; the raw image's 3x3 patches:
    57 %; benchmarks/learning_ladder.py features, RESULTS.md fifteenth round). This path gives the matching
    map the image's own detail.
    """

    def __init__(self, channels: int, match_dim: int, context_dim: int) -> None:
        super().__init__()
        c = channels
        self.convs = nn.Sequential(nn.Conv2d(3, c, 5, stride=2, padding=2), nn.ReLU(),
                                   nn.Conv2d(c, c, 3, stride=2, padding=1), nn.ReLU(),
                                   nn.Conv2d(c, c, 3, padding=1), nn.ReLU())
        self.to_match = nn.Conv2d(c, match_dim, 1)
        self.to_context = nn.Conv2d(c, context_dim, 1)
        for proj in (self.to_match, self.to_context):
            nn.init.zeros_(proj.weight)
            nn.init.zeros_(proj.bias)

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor]:
        x = self.convs(image)
        return self.to_match(x), self.to_context(x)


class MultiTaskExtractor(nn.Module):
    """forward(images (B, 3, H, W) RGB 0..255) -> FeatureMaps."""

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.layers = tuple(cfg.layers)
        self.freeze_backbone = cfg.freeze_backbone
        self.pretrained = DinoViT(cfg.embed_dim, cfg.depth, cfg.num_heads, cfg.vit_patch, cfg.pos_grid)
        self.reassemble = Reassemble(cfg.embed_dim, cfg.out_channels, cfg.features)
        f = cfg.features
        # the official depth head: 3x3 to f/2 at 8x the patch grid, then 3x3 + 1x1 at the ViT input size
        self.depth_head = FusionHead(f, 1, f // 2, DEPTH_HEAD_HIDDEN, "relu", official_path=True)
        # the prior head has the depth head's widths, so it can start from the depth head's weights
        self.prior_head = FusionHead(f, 1, f // 2, DEPTH_HEAD_HIDDEN, "sigmoid")
        self.match_head = FusionHead(f, cfg.match_dim, f, f, "none")
        self.context_head = FusionHead(f, cfg.context_dim, f, f, "none")
        self.image_stem = ImageStem(cfg.image_skip, cfg.match_dim, cfg.context_dim) if cfg.image_skip else None
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1) * 255.0, persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1) * 255.0, persistent=False)
        if self.freeze_backbone:
            self.pretrained.requires_grad_(False)
            self.pretrained.eval()
        # kept only so official files load key for key; never used in a forward pass, so no gradient (an
        # unused trainable parameter also trips DistributedDataParallel)
        for p in self.unused_parameters():
            p.requires_grad_(False)

    def unused_parameters(self) -> list[nn.Parameter]:
        """The mask token and every head's refinenet4.resConfUnit1 (refinenet4 has no skip input)."""
        heads = (self.depth_head, self.prior_head, self.match_head, self.context_head)
        return [self.pretrained.mask_token] + [p for h in heads for p in h.refinenet4.resConfUnit1.parameters()]

    @property
    def full_res_depth(self) -> bool:
        """True (default): the depth head runs Depth Anything v2's own path, its last convs at the ViT input
        resolution, then averaged down to 1/4. False: every depth conv at 1/4 resolution, several times
        cheaper (on this CPU in bf16: ~80 -> ~20 ms at 196x616), the same weights, a slightly different map."""
        return self.depth_head.official_path

    @full_res_depth.setter
    def full_res_depth(self, value: bool) -> None:
        self.depth_head.official_path = bool(value)

    def train(self, mode: bool = True) -> MultiTaskExtractor:
        super().train(mode)
        if self.freeze_backbone:
            self.pretrained.eval()  # a frozen backbone stays in inference mode
        return self

    def encode(self, images: Tensor) -> Encoded:
        h, w = check_image_size(images)
        p = self.pretrained.patch_size
        vit_size = (grid_multiple(h, p), grid_multiple(w, p))
        image = (images.to(self.mean.dtype) - self.mean) / self.std
        x = image
        if vit_size != (h, w):
            x = F.interpolate(x, size=vit_size, mode="bilinear", align_corners=False)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze_backbone):
            feats = self.pretrained.intermediate_layers(x, self.layers)
        return Encoded([t for t, _cls in feats], (vit_size[0] // p, vit_size[1] // p), vit_size,
                       (h // FEATURE_STRIDE, w // FEATURE_STRIDE),
                       image if self.image_stem is not None else None)

    def reassembled(self, enc: Encoded) -> list[Tensor]:
        """The four shared maps every head fuses, channels-last: that lets oneDNN / cuDNN pick their fast
        convolutions (measured on this CPU with bf16 autocast: a fusion head 83 -> 38 ms)."""
        return [m.contiguous(memory_format=torch.channels_last) for m in self.reassemble(enc.tokens, *enc.grid)]

    def decode(self, enc: Encoded) -> FeatureMaps:
        layers = self.reassembled(enc)
        fmap = self.match_head(layers, enc.out_size)
        cmap = self.context_head(layers, enc.out_size)
        if self.image_stem is not None:
            stem_f, stem_c = self.image_stem(enc.image)
            fmap, cmap = fmap + stem_f, cmap + stem_c
        # outputs go back to the default memory layout for their consumers
        return FeatureMaps(
            fmap=fmap.contiguous(),
            cmap=cmap.contiguous(),
            idepth=self.depth_head(layers, enc.out_size, enc.vit_size).contiguous(),
            prior=self.prior_head(layers, enc.out_size).contiguous(),
        )

    def forward(self, images: Tensor) -> FeatureMaps:
        return self.decode(self.encode(images))
