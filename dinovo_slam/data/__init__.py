"""Dataset readers behind one registry: `open_sequence(path, cfg)` -> `Sequence` of `Frame`s.

Readers (auto-detected in this order): kitti, tum, euroc, tartanair, rosbag, video, folder.
Every reader lists frames at construction and reads pixels only when a frame is requested; images
come out undistorted, resized by `data.resize` and centre-cropped to a multiple of `data.multiple`
(see `preprocess`), as uint8 HxWx3 RGB with matching `Intrinsics`.
"""
from __future__ import annotations

from .base import Sequence
from .calib import Calibration, load_calib
from .preprocess import Preprocessor
from .registry import READERS, detect_reader, open_sequence, register_reader

# Importing the reader modules registers them; the order is the auto-detection order.
from . import kitti, tum, euroc, tartanair, rosbag, video, folder  # noqa: E402,F401  isort: skip

__all__ = ["READERS", "Sequence", "Calibration", "Preprocessor", "detect_reader", "load_calib",
           "open_sequence", "register_reader"]
