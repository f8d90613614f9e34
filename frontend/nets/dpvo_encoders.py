"""DPVO's feature encoders (BasicEncoder4), with the parameter names of DPVO's `patchify.fnet.*` / `patchify.inet.*`.

conv 7x7 / 2 (3 -> 32), two residual blocks at 32, two at 64 (the first with stride 2), 1x1 conv to the output
dim: features at 1/4 resolution. The matching encoder (fnet, 128-d) uses instance norm, the context encoder
(inet, 384-d) none. Instance norm here has no affine parameters, so it adds no keys.
"""
from __future__ import annotations

from typing import Literal

from torch import Tensor, nn

Norm = Literal["instance", "none"]
BASE_DIM = 32
# DPVO scales both encoders' outputs by this.
OUTPUT_SCALE = 0.25


def _norm(kind: Norm, channels: int) -> nn.Module:
    return nn.InstanceNorm2d(channels) if kind == "instance" else nn.Identity()


class ResidualBlock(nn.Module):
    def __init__(self, in_planes: int, planes: int, norm: Norm, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, kernel_size=3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, padding=1)
        self.norm1 = _norm(norm, planes)
        self.norm2 = _norm(norm, planes)
        self.relu = nn.ReLU()
        self.downsample: nn.Module | None = None
        if stride != 1:
            self.downsample = nn.Sequential(nn.Conv2d(in_planes, planes, kernel_size=1, stride=stride),
                                            _norm(norm, planes))

    def forward(self, x: Tensor) -> Tensor:
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


class BasicEncoder4(nn.Module):
    """(B, 3, H, W) image scaled as DPVO does -> (B, output_dim, H/4, W/4)."""

    def __init__(self, output_dim: int, norm: Norm) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, BASE_DIM, kernel_size=7, stride=2, padding=3)
        self.norm1 = _norm(norm, BASE_DIM)
        self.relu1 = nn.ReLU()
        self.layer1 = nn.Sequential(ResidualBlock(BASE_DIM, BASE_DIM, norm),
                                    ResidualBlock(BASE_DIM, BASE_DIM, norm))
        self.layer2 = nn.Sequential(ResidualBlock(BASE_DIM, 2 * BASE_DIM, norm, stride=2),
                                    ResidualBlock(2 * BASE_DIM, 2 * BASE_DIM, norm))
        self.conv2 = nn.Conv2d(2 * BASE_DIM, output_dim, kernel_size=1)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        x = self.relu1(self.norm1(self.conv1(x)))
        return self.conv2(self.layer2(self.layer1(x)))


class Patchifier(nn.Module):
    """Holds DPVO's two encoders under DPVO's names (`fnet`, `inet`)."""

    def __init__(self, match_dim: int = 128, context_dim: int = 384) -> None:
        super().__init__()
        self.fnet = BasicEncoder4(match_dim, "instance")
        self.inet = BasicEncoder4(context_dim, "none")

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """images (B, 3, H, W) RGB 0..255 -> (fmap, cmap), each at H/4 x W/4."""
        # DPVO reads frames with cv2.imread and never converts them: its weights were trained on BGR.
        x = 2.0 * (images.flip(1) / 255.0) - 0.5
        return self.fnet(x) * OUTPUT_SCALE, self.inet(x) * OUTPUT_SCALE
