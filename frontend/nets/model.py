"""Model containers: `DinoVONet` (multi-task extractor + update operator) and `DPVONet` (DPVO's encoders + the
same update operator), and `NetConfig`, the architecture description every checkpoint carries.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

from torch import Tensor, nn

from dinovo_slam.errors import ConfigError

from .extractor import FeatureMaps, MultiTaskExtractor, check_image_size

Kind = Literal["dinovo", "dpvo"]
Backbone = Literal["vits14", "tiny", "cnn"]
KINDS: tuple[str, ...] = ("dinovo", "dpvo")

# Depth Anything v2 ViT-S: the DINOv2 ViT-S/14 taking layers 2, 5, 8, 11 into a DPT with 64 features.
VITS14 = dict(embed_dim=384, depth=12, num_heads=6, layers=(2, 5, 8, 11), features=64,
              out_channels=(48, 96, 192, 384), freeze_backbone=True)
# A reduced ViT for tests and CPU training; trainable by default (there are no pretrained weights for it).
TINY = dict(embed_dim=96, depth=4, num_heads=2, layers=(0, 1, 2, 3), features=32,
            out_channels=(24, 48, 96, 96), freeze_backbone=False)
BACKBONE_PRESETS: dict[str, dict[str, Any]] = {"vits14": VITS14, "tiny": TINY}


@dataclass(frozen=True)
class NetConfig:
    """Architecture of a learned frontend network. `backbone`: vits14 | tiny (dinovo), cnn (dpvo: BasicEncoder4)."""
    kind: Kind = "dinovo"
    backbone: Backbone = "vits14"
    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    vit_patch: int = 14
    pos_grid: int = 37
    layers: tuple[int, ...] = (2, 5, 8, 11)
    features: int = 64
    out_channels: tuple[int, ...] = (48, 96, 192, 384)
    freeze_backbone: bool = True
    match_dim: int = 128
    context_dim: int = 384
    patch_size: int = 3
    # channels of a small convolutional path from the image to the matching and context maps (ImageStem); 0
    # (the paper's extractor, and every official checkpoint) = none
    image_skip: int = 0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"net_config.kind={self.kind!r}: expected one of {list(KINDS)}")
        allowed = ("vits14", "tiny") if self.kind == "dinovo" else ("cnn",)
        if self.backbone not in allowed:
            raise ConfigError(f"net_config.backbone={self.backbone!r} is not available for kind={self.kind}; "
                              f"expected one of {list(allowed)}")
        if self.kind == "dinovo":
            if len(self.layers) != 4 or len(self.out_channels) != 4:
                raise ConfigError("net_config.layers and net_config.out_channels need 4 entries each")
            if max(self.layers) >= self.depth or min(self.layers) < 0:
                raise ConfigError(f"net_config.layers={list(self.layers)} out of range for depth {self.depth}")
            if self.embed_dim % self.num_heads:
                raise ConfigError(f"net_config.embed_dim={self.embed_dim} is not divisible by "
                                  f"num_heads={self.num_heads}")
            if self.features % 2:
                raise ConfigError(f"net_config.features={self.features} must be even")
        for name in ("embed_dim", "depth", "num_heads", "features", "match_dim", "context_dim", "patch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"net_config.{name}={getattr(self, name)} must be positive")
        if self.image_skip < 0 or (self.image_skip and self.kind != "dinovo"):
            raise ConfigError(f"net_config.image_skip={self.image_skip}: a non-negative channel count, dinovo only")

    @classmethod
    def preset(cls, kind: str = "dinovo", backbone: str | None = None, **overrides: Any) -> NetConfig:
        """The standard architecture of `kind` (dinovo: vits14 unless `backbone` says tiny; dpvo: cnn)."""
        if kind == "dpvo":
            return cls(kind="dpvo", backbone=backbone or "cnn", **overrides)
        backbone = backbone or "vits14"
        if backbone not in BACKBONE_PRESETS:
            raise ConfigError(f"net_config.backbone={backbone!r}: expected one of {list(BACKBONE_PRESETS)}")
        return cls(kind=kind, backbone=backbone, **{**BACKBONE_PRESETS[backbone], **overrides})  # type: ignore[arg-type]

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NetConfig:
        """Missing keys take the preset of the dict's kind/backbone; unknown keys are errors."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"net_config: unknown keys {unknown}; known: {sorted(known)}")
        d = dict(d)
        for key in ("layers", "out_channels"):
            if key in d:
                d[key] = tuple(d[key])
        kind = d.pop("kind", "dinovo")
        backbone = d.pop("backbone", None)
        return cls.preset(kind, backbone, **d)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["layers"], d["out_channels"] = list(self.layers), list(self.out_channels)
        return d


def _update_operator(cfg: NetConfig) -> nn.Module:
    from ..update import UpdateOperator  # imported late: the update operator lives in its own module

    return UpdateOperator(cfg.context_dim, cfg.patch_size)


class DinoVONet(nn.Module):
    kind = "dinovo"

    def __init__(self, cfg: NetConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or NetConfig.preset("dinovo")
        if cfg.kind != "dinovo":
            raise ConfigError(f"DinoVONet needs net_config.kind=dinovo, got {cfg.kind}")
        self.net_config = cfg
        self.extractor = MultiTaskExtractor(cfg)
        self.update = _update_operator(cfg)

    def extract(self, images: Tensor) -> FeatureMaps:
        return self.extractor(images)


class DPVONet(nn.Module):
    kind = "dpvo"

    def __init__(self, cfg: NetConfig | None = None) -> None:
        super().__init__()
        from .dpvo_encoders import Patchifier

        cfg = cfg or NetConfig.preset("dpvo")
        if cfg.kind != "dpvo":
            raise ConfigError(f"DPVONet needs net_config.kind=dpvo, got {cfg.kind}")
        self.net_config = cfg
        self.patchify = Patchifier(cfg.match_dim, cfg.context_dim)
        self.update = _update_operator(cfg)

    def extract(self, images: Tensor) -> FeatureMaps:
        check_image_size(images)
        fmap, cmap = self.patchify(images)
        return FeatureMaps(fmap=fmap, cmap=cmap, idepth=None, prior=None)
