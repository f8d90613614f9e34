"""Proximity loop edges on constructed input: a textured plane seen by an old and a recent keyframe.

The backend (a fake) holds the old keyframe's patches on the plane and slightly wrong poses; the detector
must link the pair whose predicted flow is small, measure the edges with the frontend's LK flow estimator
at the true pixels, and leave alone pairs too close in time or whose views do not overlap.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from dinovo_slam.config import FrontendConfig, LoopConfig
from dinovo_slam.frontend.classical import ClassicalFrontend
from dinovo_slam.loop.interfaces import ConstraintProposal, ObservationProposal
from dinovo_slam.loop.proximity import ProximityDetector
from dinovo_slam.types import FactorBatch, Intrinsics

W, H, F, DEPTH = 320, 160, 200.0, 10.0
INTR = Intrinsics(F, F, (W - 1) / 2, (H - 1) / 2)
TRUE_SHIFT_PX = 4.0  # the recent camera sits 4 px (0.2 units) to the right of the old one
PRED_ERROR_PX = 2.0  # the map believes 2 px less


def texture() -> np.ndarray:
    rng = np.random.default_rng(0)
    return cv2.GaussianBlur((rng.random((H, W + 40)) * 255).astype(np.uint8), (7, 7), 2.0)


def pose_x(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


AWAY = pose_x(25.0)  # a keyframe between the two, far away: the path went round a block


class FakeBackend:
    """The map view the detector reads, and (for `insert`) the writes the loop closer would ask for."""

    def __init__(self, poses: dict[int, np.ndarray], points: dict[int, np.ndarray],
                 hosted: dict[int, tuple[np.ndarray, np.ndarray]] | None = None) -> None:
        self.poses, self.points, self.batches, self.constraints = poses, points, [], []
        self.hosted = hosted or {}

    def hosted_by(self, f):
        return self.hosted.get(f)

    def has_frame(self, f):
        return f in self.poses

    def poses_wc(self, fs):
        return {f: self.poses[f] for f in fs}

    def point_w(self, p):
        return self.points[p]

    def points_w(self, ids) -> np.ndarray:
        return np.array([self.points.get(int(p), np.full(3, np.nan)) for p in ids]).reshape(-1, 3)

    def frame_scales(self, frames) -> dict:
        return {int(f): 1.0 for f in frames}

    def add(self, batch: FactorBatch):
        self.batches.append(batch)
        return list(range(batch.num_edges))

    def add_pose_constraints(self, items):
        self.constraints += [tuple(c) for c in items]
        return list(range(len(self.constraints) - len(items), len(self.constraints)))

    def is_retired(self, f):
        return False

    def is_frozen(self, pids):
        return np.zeros(len(pids), bool)


def run_round(det: ProximityDetector, backend: FakeBackend, processed: list[int]) -> int:
    """One round as the loop closer plays it: the proposals inserted, the detector told. Returns the
    observations used (edges, or PnP inliers of the pose constraints). The detector itself writes nothing."""
    before = (len(backend.batches), len(backend.constraints))
    used = 0
    for p in det.run(backend, processed):
        assert (len(backend.batches), len(backend.constraints)) == before  # proposals only
        if isinstance(p, ObservationProposal):
            det.accepted(p, backend.add(p.batch))
            used += p.batch.num_edges
        elif isinstance(p, ConstraintProposal):
            det.accepted(p, backend.add_pose_constraints(p.constraints))
            used += sum(n for _, _, n, _ in p.pairs)
        before = (len(backend.batches), len(backend.constraints))
    return used


@pytest.fixture()
def scene():
    tex = texture()
    old_img = tex[:, 20:20 + W].copy()
    new_img = tex[:, 20 + int(TRUE_SHIFT_PX):20 + int(TRUE_SHIFT_PX) + W].copy()  # content moves left
    u, v = np.meshgrid(np.arange(30, W - 30, 20), np.arange(30, H - 30, 20))
    xy = np.c_[u.ravel(), v.ravel()].astype(float)
    pts = {i: np.array([(x - INTR.cx) / F * DEPTH, (y - INTR.cy) / F * DEPTH, DEPTH]) for i, (x, y) in enumerate(xy)}
    step = (TRUE_SHIFT_PX - PRED_ERROR_PX) * DEPTH / F
    return old_img, new_img, xy, pts, step


def detector(cfg: LoopConfig) -> ProximityDetector:
    flow = ClassicalFrontend(FrontendConfig(), INTR).flow_estimator()
    return ProximityDetector(cfg, INTR, flow)


def revisit_round(scene, constraint: str):
    """One proximity round on the revisit: old keyframe 0, a far-away one (50), the recent one (100) with the
    map's slightly wrong pose. Returns the detector, the fake backend and the round's count."""
    old_img, new_img, xy, pts, step = scene
    cfg = LoopConfig(proximity=True, proximity_every=5, min_separation=30, proximity_flow_thresh=32.0,
                     proximity_constraint=constraint)
    det = detector(cfg)
    det.observe(0, old_img)
    det.observe(100, new_img)
    backend = FakeBackend({0: pose_x(0.0), 50: AWAY, 100: pose_x(step)}, pts, {0: (np.arange(len(xy)), xy)})
    return det, backend, run_round(det, backend, [0, 50, 100])


def test_links_the_overlapping_pair_at_the_measured_pixels(scene) -> None:
    _, _, xy, _, _ = scene
    det, backend, n = revisit_round(scene, "reprojection")
    assert n == len(backend.batches[0].host) and n >= 0.8 * len(xy)
    b = backend.batches[0]
    assert set(b.host.tolist()) == {0} and set(b.target_frame.tolist()) == {100}
    assert b.new_patch_ids.size == 0  # observations of landmarks already in the map
    expected = xy[b.patch_ids] - [TRUE_SHIFT_PX, 0.0]
    np.testing.assert_allclose(b.target_xy, expected, atol=0.3)  # LK found the truth, not the prediction
    assert det.summary()[0]["frame_i"] == 0 and det.summary()[0]["source"] == "proximity"
    # a second round does not link the same pair again
    assert run_round(det, backend, [0, 50, 100]) == 0


def test_no_link_when_too_close_in_time_or_far_in_view(scene) -> None:
    old_img, new_img, xy, pts, step = scene
    cfg = LoopConfig(proximity=True, proximity_every=5, min_separation=30, proximity_flow_thresh=32.0)
    det = detector(cfg)
    det.observe(0, old_img)
    det.observe(20, new_img)
    hosted = {0: (np.arange(len(xy)), xy)}
    assert run_round(det, FakeBackend({0: pose_x(0.0), 20: pose_x(step)}, pts, hosted), [0, 20]) == 0  # 20 < 30 apart
    det.observe(100, new_img)
    far = FakeBackend({0: pose_x(0.0), 50: AWAY, 100: pose_x(3.0)}, pts, hosted)  # 60 px predicted flow
    assert run_round(det, far, [0, 50, 100]) == 0 and not far.batches
    # the view ahead: close in flow, but the path between the frames is no longer than their distance
    ahead = FakeBackend({0: pose_x(0.0), 100: pose_x(step)}, pts, hosted)
    assert run_round(det, ahead, [0, 100]) == 0 and not ahead.batches


def test_links_the_pair_by_one_pose_constraint_at_the_measured_motion(scene) -> None:
    """`proximity_constraint: pose`: one pose-to-pose factor whose relative pose is the true one (0.2 units to
    the right), not the map's prediction (0.1), with a covariance that is tight along the measured axes."""
    _, _, xy, _, step = scene
    det, backend, n = revisit_round(scene, "pose")
    assert not backend.batches and len(backend.constraints) == 1
    i, j, T_ij, cov, robust = backend.constraints[0]
    assert (i, j) == (0, 100) and robust and n >= 0.8 * len(xy)
    true_x = TRUE_SHIFT_PX * DEPTH / F
    assert abs(T_ij[0, 3] - true_x) < 0.2 * abs(true_x - step), (T_ij[:3, 3], true_x, step)
    assert np.abs(T_ij[1:3, 3]).max() < 0.02 and np.allclose(T_ij[:3, :3], np.eye(3), atol=2e-3)
    sig = np.sqrt(np.diag(cov))
    assert np.all(sig > 0) and sig[3] < 0.5 * abs(true_x - step)  # x measured: the map's error is resolved at 2 sigma
    assert det.summary()[0]["inliers"] == n
    assert run_round(det, backend, [0, 50, 100]) == 0  # not linked twice
