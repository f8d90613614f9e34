"""Everything that looks at pixels: patch graph, selector, bundle adjustment, the frontends.

Importing this package touches neither CUDA nor any weights; frontends are built on demand.
"""
from __future__ import annotations

import logging
from pathlib import Path

from dinovo_slam.config import FrontendConfig
from dinovo_slam.errors import WeightsError
from dinovo_slam.types import Intrinsics

log = logging.getLogger("dinovo_slam.frontend")


def build_frontend(cfg: FrontendConfig, intrinsics: Intrinsics, device: str = "cpu", seed: int = 0):
    """The frontend named by `cfg.kind` (classical | dinovo | dpvo)."""
    if cfg.kind == "classical":
        from .classical import ClassicalFrontend

        return ClassicalFrontend(cfg, intrinsics, device=device, seed=seed)
    weights = cfg.learned.weights
    if weights in (None, "none", ""):
        raise WeightsError(
            f"frontend.kind={cfg.kind} needs trained weights, and none were given. Options: "
            "--weights FILE (or --set frontend.learned.weights=FILE) with a dinovo-slam checkpoint, "
            "depth_anything_v2_vits.pth plus training (dinovo train), DPVO's dpvo.pth for frontend.kind=dpvo; "
            "--set frontend.learned.weights=random for an untrained network (tests and benchmarks only); "
            "or --set frontend.kind=classical, the weight-free frontend")
    if weights == SHIPPED_WEIGHTS:
        weights = shipped_weights(cfg.kind)
        cfg = cfg.model_copy(update={"learned": cfg.learned.model_copy(update={"weights": str(weights)})})
    from .learned import STRIDE, LearnedFrontend

    frontend = LearnedFrontend(cfg, intrinsics, device=device, seed=seed, net=_learned_net(cfg, device, seed))
    frontend.health_pixel_scale = float(STRIDE)  # its graph lives at 1/STRIDE resolution; health in image pixels
    return frontend


RANDOM_WEIGHTS = "random"
SHIPPED_WEIGHTS = "shipped"
# the small network trained on this project's synthetic drives (weights/README.md), at the repository's root
SHIPPED_CHECKPOINT = Path(__file__).resolve().parents[1] / "weights" / "train_cpu_synthetic.pt"


def shipped_weights(kind: str) -> Path:
    """The checkpoint that `frontend.learned.weights=shipped` (the default) names, for `kind`."""
    if kind != "dinovo":
        raise WeightsError(
            f"frontend.kind={kind}: the shipped checkpoint is a dinovo network; give this kind's weights with "
            "--weights FILE (DPVO's dpvo.pth for frontend.kind=dpvo), or --set frontend.kind=classical")
    if not SHIPPED_CHECKPOINT.is_file():
        raise WeightsError(
            f"the shipped checkpoint {SHIPPED_CHECKPOINT} is not there (an install without the repository's "
            "weights/ folder): give --weights FILE, or --set frontend.kind=classical")
    return SHIPPED_CHECKPOINT


def _learned_net(cfg: FrontendConfig, device: str, seed: int):
    """The network of a learned frontend: loaded from `cfg.learned.weights`, or untrained for `random` (loudly)."""
    if cfg.learned.weights != RANDOM_WEIGHTS:
        from .weights import load_net

        return load_net(cfg.learned.weights, cfg.kind, device)
    import torch

    from .nets.model import NetConfig
    from .weights import build_net

    net_config = NetConfig.preset(cfg.kind, cfg.learned.net if cfg.kind == "dinovo" else None)
    log.warning("frontend.learned.weights=random: an untrained %s network (%s): tracking will be poor; for tests and "
                "benchmarks", cfg.kind, net_config.backbone)
    with torch.random.fork_rng(devices=[]):  # the seed fixes the net without touching the caller's RNG
        torch.manual_seed(seed)
        return build_net(cfg.kind, net_config)
