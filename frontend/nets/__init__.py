"""Networks of the learned frontends: the DINO-VO multi-task extractor (DINOv2 ViT + DPT heads), DPVO's
encoders, and the model containers that pair an extractor with the update operator.

Importing this package builds nothing and touches neither CUDA nor any weights file.
"""
from .extractor import FeatureMaps, MultiTaskExtractor
from .model import DinoVONet, DPVONet, NetConfig

__all__ = ["DPVONet", "DinoVONet", "FeatureMaps", "MultiTaskExtractor", "NetConfig"]
