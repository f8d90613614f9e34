"""The small types that readers, frontend, backend and loop modules speak through.

Nothing here imports torch or gtsam: every module may depend on this one.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (after undistortion, resize and crop)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def as_array(self) -> np.ndarray:
        return np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float64)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, sx: float, sy: float) -> "Intrinsics":
        """Intrinsics of the image resized by (sx, sy) (pixel-centre convention)."""
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5)

    def cropped(self, left: float, top: float) -> "Intrinsics":
        return Intrinsics(self.fx, self.fy, self.cx - left, self.cy - top)


@dataclass
class Frame:
    """One input image, ready for the frontend.

    `image` is uint8 HxWx3 (RGB; grayscale sources are replicated), already undistorted and
    resized/cropped; `intrinsics` match it. `pose_wc` is the ground-truth camera-to-world pose (4x4)
    when the dataset has one for this frame.
    """

    index: int
    timestamp: float
    image: np.ndarray
    intrinsics: Intrinsics
    pose_wc: np.ndarray | None = None
    depth: np.ndarray | None = None  # metres, HxW, only from synthetic worlds / RGB-D sources
    name: str = ""  # source file or message id, for error messages


@dataclass
class FactorBatch:
    """Edges that left the frontend window, with final target and weight, plus the patches they observe.

    Edge e observes patch `patch_ids[e]` (hosted by frame `host[e]`) in frame `target_frame[e]` at pixel
    `target_xy[e]`, with per-axis confidence `weight[e]` in [0, 1]. Frame ids are the frontend's frame
    indices (input frame indices of keyframes). New patches are described once, in `new_patch_*`.
    """

    host: np.ndarray  # (E,) int64
    patch_ids: np.ndarray  # (E,) int64, global patch ids
    target_frame: np.ndarray  # (E,) int64
    target_xy: np.ndarray  # (E, 2) float64 pixels
    weight: np.ndarray  # (E, 2) float64
    new_patch_ids: np.ndarray  # (P,) int64
    new_patch_host: np.ndarray  # (P,) int64
    new_patch_xy: np.ndarray  # (P, 2) pixel of the patch centre in its host frame
    new_patch_inv_depth: np.ndarray  # (P,) inverse depth in the host frame
    new_patch_rgb: np.ndarray  # (P, 3) uint8 colour
    pose_guesses_wc: dict[int, np.ndarray] = field(default_factory=dict)  # frame id -> 4x4 T_wc

    @property
    def num_edges(self) -> int:
        return int(self.host.shape[0])

    @staticmethod
    def concat(batches: "list[FactorBatch]") -> "FactorBatch":
        """One batch holding every edge and new patch of `batches` (in order); a frame's pose guess is the
        latest batch's (the frontend's guesses improve as it goes)."""
        if len(batches) == 1:
            return batches[0]
        guesses: dict[int, np.ndarray] = {}
        for b in batches:
            guesses.update(b.pose_guesses_wc)
        arrays = {f.name: np.concatenate([getattr(b, f.name) for b in batches])
                  for f in fields(FactorBatch) if f.name != "pose_guesses_wc"}
        return FactorBatch(**arrays, pose_guesses_wc=guesses)

    @staticmethod
    def empty() -> "FactorBatch":
        z = np.zeros((0,), np.int64)
        return FactorBatch(z, z, z, np.zeros((0, 2)), np.zeros((0, 2)), z, z, np.zeros((0, 2)),
                           np.zeros((0,)), np.zeros((0, 3), np.uint8))


@dataclass
class Estimate:
    """The backend's current best keyframe poses (T_wc) and patch points (world)."""

    poses_wc: dict[int, np.ndarray]
    points_w: np.ndarray  # (P, 3)
    point_ids: np.ndarray  # (P,)
    point_rgb: np.ndarray  # (P, 3) uint8


@dataclass
class LoopConstraint:
    """A relative Sim(3) between two keyframes: T_i^-1 T_j = (R, t, s), from a loop detector."""

    frame_i: int
    frame_j: int
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)
    scale: float
    inliers: int
    source: str  # "proximity" | "classical"
    measures_scale: bool = True  # False for a PnP pose (proximity): the pose graph leaves the scale ratio free
    # the structure scales the map's corrections had applied to frame_i and frame_j when this was measured
    # (IsamBackend.frame_scales): later corrections rescale the map, and a constraint kept for later pose
    # graphs is converted to the map's units of the day (loop/closer.py, in_current_units)
    scale_i: float = 1.0
    scale_j: float = 1.0


class FlowEstimator(Protocol):
    """A frontend's measurement of where points of one image are in another (for proximity loop edges).

    `src`, `dst`: images (uint8, HxWx3 or HxW) as the frames carried them; `pts` (M, 2) pixels in `src`;
    `guess` (M, 2) predicted pixels in `dst`. Returns (xy (M, 2) in `dst`, weight (M, 2) in [0, 1]; 0 where
    the point was not found).
    """

    def __call__(self, src: np.ndarray, dst: np.ndarray, pts: np.ndarray,
                 guess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ...


@dataclass(frozen=True)
class FrontendStatus:
    """What the pipeline decides on about a frontend (typed, instead of keys of its `stats()` dict)."""

    initialized: bool
    reinitialisations: int = 0  # maps started again after a tracking loss
    lost_frame_ids: tuple[int, ...] = ()  # frames with too few tracked patches

    @property
    def lost_frames(self) -> int:
        return len(self.lost_frame_ids)


@dataclass
class FramePatches:
    """The patches a frontend selected or tracks in one frame: pixels and a weight in [0, 1] each."""

    xy: np.ndarray  # (N, 2)
    weight: np.ndarray  # (N,)
