"""Everything that looks at pixels: patch graph, selector, bundle adjustment, the frontends.

Importing this package touches neither CUDA nor any weights; frontends are built on demand.
"""
from __future__ import annotations

from dinovo_slam.config import FrontendConfig
from dinovo_slam.errors import WeightsError
from dinovo_slam.types import Intrinsics


def build_frontend(cfg: FrontendConfig, intrinsics: Intrinsics, device: str = "cpu", seed: int = 0):
    """The frontend named by `cfg.kind` (classical | dinovo | dpvo)."""
    if cfg.kind == "classical":
        from .classical import ClassicalFrontend

        return ClassicalFrontend(cfg, intrinsics, device=device, seed=seed)
    if cfg.weights in (None, "none", ""):
        raise WeightsError(
            f"frontend.kind={cfg.kind} needs trained weights, and none were given. Options: "
            "--weights FILE (or --set frontend.weights=FILE) with a dinovo-slam checkpoint, "
            "depth_anything_v2_vits.pth plus training (dinovo train), DPVO's dpvo.pth for frontend.kind=dpvo; "
            "or --set frontend.kind=classical, the weight-free frontend")
    raise WeightsError(f"frontend.kind={cfg.kind}: the learned frontend is not part of this version yet "
                       "(use frontend.kind=classical)")
