"""The map-side contract of loop closure: what detectors read, what they propose, and who writes.

- `MapView`: the map as the detectors and the loop closer read it (the backend's estimate and the run's one
  observation store); nothing in it writes.
- `LoopDetector`: a detector sees every tracked frame (`observe`) and, for each keyframe whose structure has
  reached the map, returns proposals (`propose`). It never writes the map; the closer reports back what was
  accepted (`accepted`). The closer keeps a list of them: a third detector that returns `LoopProposal`s is
  added without editing it.
- Proposals: `LoopProposal` (a loop the closer judges: plausibility, agreement with the map, Sim(3) pose
  graph and re-seed), `ObservationProposal` (reprojection edges on landmarks still in the optimisation),
  `ConstraintProposal` (pose constraints between frames still in the optimisation), `RetiredLinkProposal`
  (pose constraints to retired frames: a prior, or a pose-graph correction when the map disagrees),
  `Rejection` (a candidate the detector dismissed, for the statistics).
- `MapWriter`: the map service's write side, the only path into the graph (dinovo_slam/mapping.py).
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from dinovo_slam.types import FactorBatch, LoopConstraint

# (frame_i, frame_j, T_ij 4x4, sigmas or 6x6 covariance, robust): a pose constraint as the backend takes it
PoseConstraint = tuple[int, int, np.ndarray, Any, bool]


class MapView(Protocol):
    """Read-only map: poses and points of the backend's estimate, and the observations of every batch."""

    def has_frame(self, frame_id: int) -> bool: ...
    def frame_ids(self) -> list[int]: ...
    def pose_wc(self, frame_id: int) -> np.ndarray: ...
    def poses_wc(self, frame_ids: Iterable[int]) -> dict[int, np.ndarray]: ...
    def points_w(self, patch_ids: Iterable[int]) -> np.ndarray: ...
    def is_frozen(self, patch_ids: Iterable[int]) -> np.ndarray: ...
    def is_retired(self, frame_id: int) -> bool: ...
    def frame_scales(self, frame_ids: Iterable[int]) -> dict[int, float]: ...
    def pose_graph_edges(self) -> dict[tuple[int, int], np.ndarray]: ...
    def observed_in(self, frame_id: int) -> tuple[np.ndarray, np.ndarray]: ...
    def hosted_by(self, frame_id: int) -> tuple[np.ndarray, np.ndarray] | None: ...
    def host_frames(self) -> list[int]: ...


class MapWriter(Protocol):
    """The writes loop closure may ask of the map service; each returns the new factors' indices."""

    def add_observations(self, batch: FactorBatch) -> list[int]: ...
    def add_pose_constraints(self, constraints: Sequence[PoseConstraint]) -> list[int]: ...
    def remove_factors(self, indices: Iterable[int]) -> None: ...
    def correct(self, poses_wc: Mapping[int, np.ndarray], scales: Mapping[int, float],
                constraints: Sequence[PoseConstraint]) -> list[int]: ...


@dataclass
class LoopProposal:
    constraint: LoopConstraint
    score: float


@dataclass
class ObservationProposal:
    batch: FactorBatch
    pairs: list[tuple[int, int, int, float]]  # (old frame, new frame, edges, mean flow px), in batch order


@dataclass
class ConstraintProposal:
    constraints: list[PoseConstraint]
    pairs: list[tuple[int, int, int, float]]  # per constraint: (old frame, new frame, inliers, mean flow px)
    note: str = ""


@dataclass
class RetiredLinkProposal:
    constraint: LoopConstraint  # scale left free: PnP does not measure it
    T_ij: np.ndarray
    covariance: np.ndarray
    flow_px: float


@dataclass
class Rejection:
    info: dict[str, Any] = field(default_factory=dict)  # frame_i, frame_j, reason and the detector's figures


Proposal = LoopProposal | ObservationProposal | ConstraintProposal | RetiredLinkProposal | Rejection


@dataclass
class DetectionContext:
    """What the closer tells a detector about the keyframe it proposes for."""

    processed: list[int]  # keyframes processed so far, oldest first (this one last)
    corrected: bool  # the map was corrected at this keyframe (a revisit now reprojects with small flow)
    loops_allowed: bool  # a LoopProposal would be considered now (no cooldown, no pending correction)


class LoopDetector(Protocol):
    name: str
    timings: dict[str, list[float]]

    def observe(self, frame_id: int, gray: np.ndarray) -> None: ...
    def forget(self, frame_id: int) -> None: ...
    def observed(self) -> list[int]: ...
    def clear(self) -> None: ...
    def propose(self, view: MapView, keyframe: int, ctx: DetectionContext) -> Iterable[Proposal]: ...
    def accepted(self, proposal: Proposal, factor_ids: list[int]) -> None: ...
    def summary(self) -> list[dict[str, Any]]: ...
