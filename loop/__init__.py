"""Loop closure: proximity edges and classical ORB-retrieval loops with a Sim(3) pose-graph correction."""
from __future__ import annotations

import logging
from collections.abc import Callable

from dinovo_slam.config import LoopConfig
from dinovo_slam.types import FlowEstimator, Intrinsics


def build_loop_closer(cfg: LoopConfig, intrinsics: Intrinsics, seed: int = 0,
                      solve_pose_graph: Callable | None = None, flow: FlowEstimator | None = None,
                      min_weight: float = 0.05):
    """The pipeline's loop module: a LoopCloser over the configured detectors (none: it does nothing).

    `solve_pose_graph` (poses_wc, loop constraints) -> result with `poses_wc`, `scales`: the backend's Sim(3)
    pose graph (`dinovo_slam.backend.pose_graph.optimize_pose_graph`), handed in by the pipeline because
    loop/ never imports the backend. `flow`: the frontend's flow estimator for proximity edges (without one,
    proximity loop closure is off, with a warning). `min_weight`: the backend's (`backend.min_weight`):
    weaker observations are not in its map, so they give the detectors no depth and make no edge.
    """
    from .closer import LoopCloser
    from .interfaces import LoopDetector

    if cfg.classical and solve_pose_graph is None:
        raise ValueError("classical loop closure needs a pose-graph solver")
    detectors: list[LoopDetector] = []
    if cfg.classical:  # first: a loop it closes at a keyframe triggers a proximity round there
        from .classical import ClassicalDetector
        from .vocabulary import Vocabulary

        detectors.append(ClassicalDetector(cfg, intrinsics, Vocabulary.load(cfg.vocabulary), seed))
    if cfg.proximity and flow is None:
        logging.getLogger("dinovo_slam.loop").warning("the frontend offers no flow estimator: proximity loop "
                                                      "closure is off")
    elif cfg.proximity:
        from .proximity import ProximityDetector

        detectors.append(ProximityDetector(cfg, intrinsics, flow, min_weight))
    return LoopCloser(cfg, solve_pose_graph, detectors)
