"""Both frontends implement the one Frontend protocol (frontend/protocol.py), and its typed status says what
the pipeline acts on: initialised, re-initialisations, lost frames."""
from __future__ import annotations

import numpy as np
import pytest

from dinovo_slam.config import FrontendConfig
from dinovo_slam.frontend.classical import ClassicalFrontend
from dinovo_slam.frontend.learned import LearnedFrontend
from dinovo_slam.frontend.protocol import Frontend
from dinovo_slam.types import FramePatches, FrontendStatus, Intrinsics

INTR = Intrinsics(200.0, 200.0, 159.5, 79.5)


def test_both_frontends_implement_the_protocol() -> None:
    for cls in (ClassicalFrontend, LearnedFrontend):
        missing = [m for m in ("track", "finish", "keyframe_poses_wc", "window_poses_wc", "trajectory_wc",
                               "apply_correction", "status", "stats", "flow_estimator", "frame_patches",
                               "health_sample") if not callable(getattr(cls, m, None))]
        assert not missing, (cls.__name__, missing)
    fe = ClassicalFrontend(FrontendConfig(), INTR)
    assert isinstance(fe, Frontend)
    assert fe.flow_estimator() is not None  # the classical frontend measures proximity edges with LK


def test_the_status_is_typed_and_follows_the_frontend() -> None:
    fe = ClassicalFrontend(FrontendConfig(), INTR)
    assert fe.status() == FrontendStatus(initialized=False)
    fe.initialized, fe.restarts, fe.lost_ids = True, 2, [5, 6, 9]
    st = fe.status()
    assert st.initialized and st.reinitialisations == 2 and st.lost_frame_ids == (5, 6, 9) and st.lost_frames == 3


def test_frame_patches_are_the_edges_into_a_frame_or_a_new_keyframes_own() -> None:
    fe = ClassicalFrontend(FrontendConfig(), INTR)
    g = fe.graph
    g.add_keyframe(0, np.eye(4))
    g.add_patches(0, np.array([[10.0, 20.0], [30.0, 40.0]]), np.ones(2), np.zeros((2, 3), np.uint8))
    own = fe.frame_patches(0)
    assert isinstance(own, FramePatches) and own.xy.tolist() == [[10.0, 20.0], [30.0, 40.0]]
    assert own.weight.tolist() == [1.0, 1.0]
    g.add_keyframe(1, np.eye(4))
    g.add_edges(g.p_id[:1], 1, np.array([[12.0, 21.0]]), np.array([0.25]))
    seen = fe.frame_patches(1)
    assert seen.xy.tolist() == [[12.0, 21.0]] and seen.weight.tolist() == [pytest.approx(0.25)]
    assert fe.frame_patches(7) is None
