"""dinovo-slam: monocular deep visual SLAM (DINO-VO frontend, GTSAM iSAM2 backend, loop closure)."""

__version__ = "0.1.0"
