"""DPT pieces of Depth Anything v2: the reassemble layers (shared by all heads) and fusion heads.

Reassemble: four token maps from the ViT -> 1x1 `projects` -> `resize_layers` (4x up, 2x up, identity, 2x down)
-> 3x3 `layerN_rn` convs to `features` channels. Fusion head: `refinenet4..1` (FeatureFusionBlock: residual conv
units, bilinear upsampling with align_corners=True, 1x1 `out_conv`) and an output stack `output_conv1`,
`output_conv2` (conv3x3, ReLU, conv1x1) with the layout of Depth Anything v2's depth head, so a head whose
widths equal the depth head's can be initialised from it.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch.nn.functional as F
from torch import Tensor, nn

Activation = Literal["relu", "sigmoid", "none"]
# Depth Anything v2's depth head narrows to this many channels before its final 1x1 conv.
DEPTH_HEAD_HIDDEN = 32


class Reassemble(nn.Module):
    """Token maps of four ViT layers -> four feature maps at 4x, 2x, 1x, 1/2x the patch grid, `features` wide."""

    def __init__(self, embed_dim: int, out_channels: Sequence[int], features: int) -> None:
        super().__init__()
        if len(out_channels) != 4:
            raise ValueError(f"reassemble needs 4 out_channels, got {list(out_channels)}")
        c = list(out_channels)
        self.projects = nn.ModuleList(nn.Conv2d(embed_dim, ch, kernel_size=1) for ch in c)
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(c[0], c[0], kernel_size=4, stride=4),
            nn.ConvTranspose2d(c[1], c[1], kernel_size=2, stride=2),
            nn.Identity(),
            nn.Conv2d(c[3], c[3], kernel_size=3, stride=2, padding=1),
        ])
        self.layer1_rn = nn.Conv2d(c[0], features, kernel_size=3, padding=1, bias=False)
        self.layer2_rn = nn.Conv2d(c[1], features, kernel_size=3, padding=1, bias=False)
        self.layer3_rn = nn.Conv2d(c[2], features, kernel_size=3, padding=1, bias=False)
        self.layer4_rn = nn.Conv2d(c[3], features, kernel_size=3, padding=1, bias=False)

    def forward(self, tokens: Sequence[Tensor], grid_h: int, grid_w: int) -> list[Tensor]:
        """tokens: four (B, N, C) patch-token tensors with N = grid_h * grid_w."""
        rn = (self.layer1_rn, self.layer2_rn, self.layer3_rn, self.layer4_rn)
        out = []
        for i, t in enumerate(tokens):
            x = t.transpose(1, 2).reshape(t.shape[0], t.shape[-1], grid_h, grid_w)
            x = self.resize_layers[i](self.projects[i](x))
            out.append(rn[i](x))
        return out


class ResidualConvUnit(nn.Module):
    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, kernel_size=3, padding=1)
        self.conv2 = nn.Conv2d(features, features, kernel_size=3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FeatureFusionBlock(nn.Module):
    """(previous path [, skip]) -> resConfUnit1(skip) added -> resConfUnit2 -> bilinear resize -> out_conv.

    `resConfUnit1` exists in every block (the official refinenet4 has one and never uses it) so that the
    official state dict loads without unexpected keys.
    """

    def __init__(self, features: int) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, kernel_size=1)
        self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: Tensor, skip: Tensor | None = None, size: tuple[int, int] | None = None) -> Tensor:
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        else:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


def _activation(name: Activation) -> nn.Module:
    return {"relu": nn.ReLU(), "sigmoid": nn.Sigmoid(), "none": nn.Identity()}[name]


class FusionHead(nn.Module):
    """Fusion of the four reassembled maps, then an output stack; the result is brought to `out_size`.

    `official_path=True` is Depth Anything v2's depth head: refinenet1 upsamples 2x, output_conv1 runs there,
    the map is upsampled to the ViT input resolution for output_conv2, and only then reduced (area average,
    which keeps a positive depth positive) to `out_size`. Otherwise refinenet1 resizes straight to `out_size`
    and both output convs run at that (1/4) resolution, which is several times cheaper.
    """

    def __init__(self, features: int, out_dim: int, hidden1: int, hidden2: int, activation: Activation,
                 official_path: bool = False) -> None:
        super().__init__()
        self.official_path = official_path
        self.refinenet1 = FeatureFusionBlock(features)
        self.refinenet2 = FeatureFusionBlock(features)
        self.refinenet3 = FeatureFusionBlock(features)
        self.refinenet4 = FeatureFusionBlock(features)
        self.output_conv1 = nn.Conv2d(features, hidden1, kernel_size=3, padding=1)
        self.output_conv2 = nn.Sequential(
            nn.Conv2d(hidden1, hidden2, kernel_size=3, padding=1),
            nn.ReLU(),
            nn.Conv2d(hidden2, out_dim, kernel_size=1),
            _activation(activation),
        )

    def forward(self, layers: Sequence[Tensor], out_size: tuple[int, int],
                vit_size: tuple[int, int] | None = None) -> Tensor:
        l1, l2, l3, l4 = layers
        path = self.refinenet4(l4, size=tuple(l3.shape[-2:]))
        path = self.refinenet3(path, l3, size=tuple(l2.shape[-2:]))
        path = self.refinenet2(path, l2, size=tuple(l1.shape[-2:]))
        if self.official_path:
            if vit_size is None:
                raise ValueError("the official depth path needs the ViT input size")
            path = self.refinenet1(path, l1)
            x = F.interpolate(self.output_conv1(path), size=vit_size, mode="bilinear", align_corners=True)
            x = self.output_conv2(x)
            return x if tuple(x.shape[-2:]) == out_size else F.interpolate(x, size=out_size, mode="area")
        path = self.refinenet1(path, l1, size=out_size)
        return self.output_conv2(self.output_conv1(path))
