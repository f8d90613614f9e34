"""The interface every frontend offers the pipeline (DPVO's streaming `track(frame)` then `finish()`)."""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from dinovo_slam.health import HealthSample
from dinovo_slam.types import FactorBatch, FlowEstimator, Frame, FramePatches, FrontendStatus


@runtime_checkable
class Frontend(Protocol):
    """Everything the pipeline and the viewer use of a frontend (both frontends implement it)."""

    def track(self, frame: Frame) -> FactorBatch:
        """Consume one frame; return the edges frozen by it (often empty)."""
        ...

    def finish(self) -> FactorBatch:
        """Freeze and return every remaining edge; the frontend takes no more frames."""
        ...

    def keyframe_poses_wc(self) -> dict[int, np.ndarray]:
        """The frontend's current estimate (T_wc) of every keyframe it has seen, by frame index."""
        ...

    def window_poses_wc(self) -> dict[int, np.ndarray]:
        """T_wc of the keyframes still in the frontend's graph (what a correction can move)."""
        ...

    def trajectory_wc(self, keyframe_poses_wc: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
        """A pose (T_wc) for every frame tracked so far; keyframe poses may be given (e.g. the backend's)."""
        ...

    def apply_correction(self, poses_wc: dict[int, np.ndarray]) -> None:
        """Move the window to better estimates (after a backend or loop correction)."""
        ...

    def status(self) -> FrontendStatus:
        """Initialised or not, re-initialisations, lost frames: what the pipeline acts on."""
        ...

    def stats(self) -> dict[str, float]:
        """Timings and counters for metrics.json (reported, never acted on)."""
        ...

    def flow_estimator(self) -> FlowEstimator | None:
        """The flow/weight measurement between two arbitrary images that proximity loop closure needs;
        None when the frontend has none (proximity is then off, with a warning)."""
        ...

    def frame_patches(self, frame_id: int) -> FramePatches | None:
        """The patches observed in (or, for a new keyframe, selected in) `frame_id`: the live viewer."""
        ...

    def health_sample(self, min_weight: float) -> HealthSample | None:
        """The health of the newest keyframe (dinovo_slam/health.py), once per tracked frame; None before
        initialisation. Edges count as inliers from `min_weight` (the backend's) up."""
        ...
