"""GTSAM backend: the iSAM2 map of keyframe poses and patch landmarks (no torch, no frontend/loop imports)."""
from .isam_backend import MIN_OBSERVATIONS, BackendError, IsamBackend, UpdateRecord

__all__ = ["IsamBackend", "BackendError", "UpdateRecord", "MIN_OBSERVATIONS"]
