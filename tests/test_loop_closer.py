"""The classical loop chain (retrieval, consistency, verification, plausibility, correction) on constructed
input with ground truth: a loop of 130 keyframes whose 'streets' repeat the same four places three times
(identical modules, as in the `aliasing` world) and end where they began.

The map is a fake backend: drifted poses, and map points on a plane 8 units in front of every camera (what
the real backend's patches would give). Every accepted loop is checked against the ground-truth poses.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from dinovo_slam.backend.pose_graph import optimize_pose_graph
from dinovo_slam.config import LoopConfig
from dinovo_slam.loop.classical import ClassicalDetector
from dinovo_slam.loop.closer import LoopCloser, PathLengths, rotation_angle_deg
from dinovo_slam.loop.vocabulary import train_vocabulary
from dinovo_slam.map_io import ObservationLog
from dinovo_slam.types import Estimate, FactorBatch, Frame, Intrinsics

W, H, F = 320, 160, 200.0
INTR = Intrinsics(F, F, (W - 1) / 2, (H - 1) / 2)
BLOCK, PLACES, N = 10, 4, 130  # 10 keyframes per place; place = block % 4; frames 120.. revisit 0..
STEP = 2.0  # map units per keyframe
SHIFT_PX = STEP * F / 8.0 / 4.0  # image shift per keyframe (sideways camera, plane at depth 8)
DEPTH = 8.0
GRID = 8  # px between map observations


def place_texture(k: int) -> np.ndarray:
    rng = np.random.default_rng(500 + k)
    img = np.full((H, W + int(SHIFT_PX * BLOCK) + 8), 120, np.uint8)
    for _ in range(160):
        x, y = int(rng.integers(0, img.shape[1])), int(rng.integers(0, H))
        c = int(rng.integers(0, 256))
        if rng.random() < 0.5:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(4, 30)), y + int(rng.integers(4, 30))), c, -1)
        else:
            cv2.circle(img, (x, y), int(rng.integers(3, 14)), c, -1)
    return img


TEXTURES = [place_texture(k) for k in range(PLACES)]


def image(k: int) -> np.ndarray:
    kk = k % 120
    tex = TEXTURES[(kk // BLOCK) % PLACES]
    x = int(round(SHIFT_PX * (kk % BLOCK)))
    return np.ascontiguousarray(tex[:, x:x + W])


def gt_pose(k: int) -> np.ndarray:
    """A circle of 120 keyframes (then around again); the camera looks outwards, to the side of travel."""
    a = 2 * np.pi * (k % 120) / 120
    r = 120 * STEP / (2 * np.pi)
    T = np.eye(4)
    c, s = np.cos(a), np.sin(a)
    T[:3, :3] = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    T[:3, 3] = [r * np.sin(a), 0.0, -r * np.cos(a)]
    return T


def drift(k: int) -> np.ndarray:
    """The map's error: a slow yaw and a sideways offset that grow along the loop (about 3 units at the end)."""
    a = 0.0004 * k
    D = np.eye(4)
    D[:3, :3] = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    D[:3, 3] = [0.02 * k, 0.0, 0.0]
    return D


class FakeBackend:
    """The loop closer's map: a read view (poses, points, the observation store) and the writer it asks."""

    def __init__(self) -> None:
        self.observations = ObservationLog()
        self.poses: dict[int, np.ndarray] = {}
        self.points: dict[int, np.ndarray] = {}
        self.constraints: list[tuple[int, int]] = []
        self.removed: list[int] = []
        self.retired: set[int] = set()
        self.reseeds = 0

    def add_frame(self, k: int) -> None:
        self.observations.add(self._frame_batch(k))

    def observed_in(self, f: int):
        return self.observations.in_frame(f)

    def hosted_by(self, f: int):
        return self.observations.hosted_by(f)

    def host_frames(self, start: int = 0) -> list[int]:
        return self.observations.host_frames(start)

    def _frame_batch(self, k: int) -> FactorBatch:
        self.poses[k] = drift(k) @ gt_pose(k)
        u, v = np.meshgrid(np.arange(4, W - 4, GRID), np.arange(4, H - 4, GRID))
        xy = np.c_[u.ravel(), v.ravel()].astype(float)
        P_c = np.c_[(xy[:, 0] - INTR.cx) / F * DEPTH, (xy[:, 1] - INTR.cy) / F * DEPTH, np.full(len(xy), DEPTH)]
        P_w = P_c @ self.poses[k][:3, :3].T + self.poses[k][:3, 3]
        ids = np.arange(len(xy)) + 10_000 * k
        for i, p in zip(ids, P_w):
            self.points[int(i)] = p
        z = np.zeros((0,), np.int64)
        return FactorBatch(z, z, z, np.zeros((0, 2)), np.zeros((0, 2)), ids, np.full(len(ids), k), xy,
                           np.full(len(ids), 1 / DEPTH), np.zeros((len(ids), 3), np.uint8))

    def has_frame(self, f: int) -> bool:
        return f in self.poses

    def frame_ids(self) -> list[int]:
        return sorted(self.poses)

    def pose_wc(self, f: int) -> np.ndarray:
        return self.poses[f]

    def poses_wc(self, fs) -> dict[int, np.ndarray]:
        return {int(f): self.poses[int(f)] for f in fs}

    def pose_graph_edges(self) -> dict:
        return {}  # nothing retired

    def point_w(self, p: int) -> np.ndarray:
        return self.points[p]

    def points_w(self, ids) -> np.ndarray:
        return np.array([self.points.get(int(p), np.full(3, np.nan)) for p in ids]).reshape(-1, 3)

    def frame_scales(self, frames) -> dict:
        return {int(f): 1.0 for f in frames}

    def estimate(self) -> Estimate:
        return Estimate(dict(self.poses), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 3), np.uint8))

    def correct(self, poses, scales, constraints=()) -> list[int]:
        self.reseeds += 1
        self.poses.update({int(f): np.asarray(T) for f, T in poses.items()})
        return [self.add_pose_constraint(*c)[0] for c in constraints]

    def add_pose_constraint(self, i, j, T, sigmas, robust=False) -> list[int]:
        self.constraints.append((i, j))
        return [len(self.constraints) - 1]

    def is_retired(self, f: int) -> bool:
        return f in self.retired

    def add_pose_constraints(self, constraints) -> list[int]:
        return [self.add_pose_constraint(*c)[0] for c in constraints]

    def remove_factors(self, ids) -> None:
        self.removed += list(ids)


@pytest.fixture(scope="module")
def run():
    vocab = train_vocabulary([image(k) for k in range(0, 120, 8)], words=64, seed=0)
    cfg = LoopConfig(classical=True, retrieval_separation=30, retrieval_score=0.04, temporal_consistency=3,
                     min_inliers=30, loop_cooldown=5)
    closer = LoopCloser(cfg, optimize_pose_graph, [ClassicalDetector(cfg, INTR, vocab)])
    return closer, drive(closer)


def drive(closer: LoopCloser) -> "FakeBackend":
    """The N keyframes through the closer, each after its backend update, as the map service does."""
    backend = FakeBackend()
    for k in range(N):
        rgb = np.repeat(image(k)[:, :, None], 3, axis=2)
        closer.observe_frame(Frame(k, 0.1 * k, rgb, INTR))
        backend.add_frame(k)
        closer.after_update(backend, backend)
    return backend


def gt_distance(i: int, j: int) -> float:
    return float(np.linalg.norm(gt_pose(i)[:3, 3] - gt_pose(j)[:3, 3]))


def test_no_false_loop_among_identical_places(run) -> None:
    closer, _ = run
    aliased = [r for r in closer.rejected if "disagreement" in r.get("reason", "")]
    assert aliased, "the repeated places must reach verification (otherwise this test proves nothing)"
    for r in aliased:
        assert gt_distance(r["frame_i"], r["frame_j"]) > 20.0  # what plausibility caught were aliases
    for loop in closer.loops:
        c = loop.constraint
        assert gt_distance(c.frame_i, c.frame_j) < 1.0, (c.frame_i, c.frame_j)


def test_the_true_revisit_is_closed(run) -> None:
    closer, backend = run
    assert closer.loops, closer.rejected[-5:]
    c = closer.loops[0].constraint
    assert c.frame_j >= 120 and c.frame_i < BLOCK
    # every loop is a constraint; only those the map disagreed with re-seeded it (the first one at least)
    assert closer.loops[0].corrected
    assert backend.reseeds == sum(l.corrected for l in closer.loops)
    assert len(backend.constraints) == len(closer.loops)
    # the correction undid the drift at the revisit: the loop's frames now sit where ground truth has them
    rel = np.linalg.inv(backend.poses[c.frame_i]) @ backend.poses[c.frame_j]
    assert np.linalg.norm(rel[:3, 3]) < 0.3
    summary = closer.summary()
    assert summary[0]["source"] == "classical" and summary[0]["inliers"] >= 30


def test_a_loop_the_map_later_contradicts_is_removed_by_factor_index() -> None:
    from dinovo_slam.loop.closer import AcceptedLoop
    from dinovo_slam.types import LoopConstraint

    closer = LoopCloser(LoopConfig(classical=True), optimize_pose_graph)
    backend = FakeBackend()
    for k in range(0, 60, 2):
        backend.poses[k] = gt_pose(k)
    rel = np.linalg.inv(gt_pose(0)) @ gt_pose(58)
    good = AcceptedLoop(LoopConstraint(0, 58, rel[:3, :3], rel[:3, 3], 1.0, 40, "classical"), 0.5, 0, 0, [7])
    wrong = AcceptedLoop(LoopConstraint(0, 40, np.eye(3), np.zeros(3), 1.0, 40, "classical"), 0.5, 0, 0, [9])
    closer.loops = [good, wrong]
    closer._check_loops(backend, backend)
    assert backend.removed == [9] and wrong.removed and not good.removed
    assert closer.stats()["removed"] == 1


def test_conflicting_loops_keep_the_better_supported_one() -> None:
    from dinovo_slam.loop.closer import AcceptedLoop
    from dinovo_slam.types import LoopConstraint

    closer = LoopCloser(LoopConfig(classical=True), optimize_pose_graph)
    backend = FakeBackend()
    for k in range(0, 120, 2):
        backend.poses[k] = gt_pose(k)

    def loop(j: int, scale: float, inliers: int) -> LoopConstraint:
        rel = np.linalg.inv(gt_pose(0)) @ gt_pose(j)
        return LoopConstraint(0, j, rel[:3, :3], rel[:3, 3], scale, inliers, "classical")

    assert closer._correct(backend, backend, loop(110, 1.0, 40), 0.5)
    # a weaker loop claiming a 25 % scale change at nearly the same place conflicts: rejected
    assert not closer._correct(backend, backend, loop(112, 1.25, 35), 0.5)
    assert len(closer.loops) == 1 and backend.removed == []
    # a stronger one that conflicts with the first replaces it (its factors leave the backend)
    assert closer._correct(backend, backend, loop(114, 1.25, 90), 0.5)
    assert closer.loops[0].removed and backend.removed == closer.loops[0].factor_ids
    assert not closer.loops[1].removed


def test_a_loop_the_map_agrees_with_needs_no_correction() -> None:
    """A revisit closes loops every few keyframes; once the map agrees with a loop to within
    loop.correct_min_steps keyframe steps, it goes in as a constraint without a pose graph and re-seed."""
    from dinovo_slam.types import LoopConstraint

    backend = FakeBackend()
    for k in range(0, 120, 2):
        backend.poses[k] = gt_pose(k)
    rel = np.linalg.inv(gt_pose(0)) @ gt_pose(110)

    def loop(offset: float) -> LoopConstraint:  # the true relative pose, its translation moved sideways
        return LoopConstraint(0, 110, rel[:3, :3], rel[:3, 3] + [offset, 0.0, 0.0], 1.0, 40, "classical")

    closer = LoopCloser(LoopConfig(classical=True), optimize_pose_graph)
    step = 2 * STEP  # every other keyframe is in the map
    assert not closer._agrees(backend, loop(0.0))  # the map's first loop always corrects it
    assert closer._correct(backend, backend, loop(0.0), 0.5) and backend.reseeds == 1
    backend.constraints.clear()
    assert not closer._agrees(backend, loop(1.0 * step))  # both ends in iSAM2: a re-seed applies its scale
    backend.retired = {0}
    assert closer._agrees(backend, loop(1.0 * step)) and not closer._agrees(backend, loop(6.0 * step))
    rescaled = dataclasses.replace(loop(0.0), scale=1.3)  # a scale change beyond loop.correct_min_scale
    assert not closer._agrees(backend, rescaled)
    off = LoopCloser(LoopConfig(classical=True, correct_min_steps=0.0), optimize_pose_graph)
    off.loops = list(closer.loops)
    assert not off._agrees(backend, loop(0.0))  # 0: every loop corrects the map

    closer._accept(backend, backend, loop(0.5 * step), 0.5)
    assert backend.reseeds == 1 and backend.constraints == [(0, 110)]
    assert not closer.loops[1].corrected and closer.summary()[1]["corrected"] is False


def test_a_third_detector_plugs_in_through_the_protocol() -> None:
    """Detectors only read the map and propose (loop/interfaces.py): a detector the closer has never heard of
    that proposes the true revisit gets it judged, corrected through the writer and reported back."""
    from dinovo_slam.loop.interfaces import LoopProposal, Rejection
    from dinovo_slam.types import LoopConstraint

    class OracleDetector:
        name = "oracle"

        def __init__(self) -> None:
            self.timings: dict = {}
            self.seen: list[int] = []
            self.accepted_ids: list[list[int]] = []

        def observe(self, fid, gray):
            self.seen.append(fid)

        def forget(self, fid):
            pass

        def observed(self):
            return list(self.seen)

        def clear(self):
            pass

        def propose(self, view, keyframe, ctx):
            if keyframe != 120:
                return []
            rel = np.linalg.inv(gt_pose(0)) @ gt_pose(120)
            return [Rejection(dict(frame_i=60, frame_j=120, reason="oracle: not a revisit")),
                    LoopProposal(LoopConstraint(0, 120, rel[:3, :3], rel[:3, 3], 1.0, 99, "oracle"), 1.0)]

        def accepted(self, proposal, factor_ids):
            self.accepted_ids.append(list(factor_ids))

        def summary(self):
            return []

    oracle = OracleDetector()
    closer = LoopCloser(LoopConfig(), optimize_pose_graph, [oracle])
    backend = FakeBackend()
    for k in range(121):
        closer.observe_gray(k, image(k))
        backend.add_frame(k)
        closer.after_update(backend, backend)
    assert oracle.seen == list(range(121))
    assert [l.constraint.source for l in closer.loops] == ["oracle"] and backend.reseeds == 1
    assert oracle.accepted_ids == [closer.loops[0].factor_ids]
    assert closer.rejected[0]["reason"] == "oracle: not a revisit"
    # the drift at the revisit (about 2.4 units) is undone: the loop's frames sit where ground truth has them
    rel = np.linalg.inv(backend.poses[0]) @ backend.poses[120]
    before = np.linalg.inv(drift(0) @ gt_pose(0)) @ drift(120) @ gt_pose(120)
    truth = np.linalg.inv(gt_pose(0)) @ gt_pose(120)
    assert np.linalg.norm(rel[:3, 3] - truth[:3, 3]) < 0.5 * np.linalg.norm(before[:3, 3] - truth[:3, 3])
    assert closer.stats()["oracle_calls"] == 121


def test_the_map_services_view_cannot_write() -> None:
    """The loop module reads the map through MapReader, which offers no write; the service writes."""
    from dinovo_slam.mapping import MapReader, MapService

    reads = {n for n in dir(MapReader) if not n.startswith("_")}
    assert reads == {"has_frame", "frame_ids", "pose_wc", "poses_wc", "points_w", "is_frozen", "is_retired",
                     "frame_scales", "pose_graph_edges", "observed_in", "hosted_by", "host_frames"}
    writes = {"add_observations", "add_pose_constraints", "remove_factors", "correct"}
    assert writes <= set(dir(MapService))


def test_querying_every_third_keyframe_still_closes_the_revisit_and_describes_a_third() -> None:
    """loop.retrieval_every=3 (kitti_loop_long): ORB, words and the database for every third keyframe only;
    the 10-keyframe revisit still gives the three consistent queries a loop needs, and the loop is true."""
    vocab = train_vocabulary([image(k) for k in range(0, 120, 8)], words=64, seed=0)
    cfg = LoopConfig(classical=True, retrieval_separation=30, retrieval_score=0.04, temporal_consistency=3,
                     min_inliers=30, loop_cooldown=5, retrieval_every=3)
    detector = ClassicalDetector(cfg, INTR, vocab)
    closer = LoopCloser(cfg, optimize_pose_graph, [detector])
    drive(closer)
    assert sorted(detector.bows) == list(range(0, N, 3))  # the others were never described
    assert not detector._pending  # nor kept
    assert closer.loops, closer.rejected[-5:]
    for loop in closer.loops:
        c = loop.constraint
        assert c.frame_j >= 120 and gt_distance(c.frame_i, c.frame_j) < 1.0, (c.frame_i, c.frame_j)


def test_path_lengths_sum_the_steps_between_two_frames() -> None:
    """PathLengths (one cumulative sum, read by every kept-loop check) against the sum of the steps over the
    frames a..b, for ends that are keyframes and ends that fall between them."""
    rng = np.random.default_rng(5)
    frames = np.sort(rng.choice(500, 120, replace=False))
    poses = {}
    for f in frames.tolist():
        T = np.eye(4)
        T[:3, 3] = rng.normal(size=3) * 3.0
        poses[f] = T
    paths = PathLengths(poses)
    for a, b in [(int(frames[0]), int(frames[-1])), (3, 250), (frames[10], frames[11]), (100, 101), (400, 10)]:
        inside = [f for f in frames.tolist() if a <= f <= b]
        c = np.array([poses[f][:3, 3] for f in inside]).reshape(-1, 3)
        want = float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()) if len(c) > 1 else 0.0
        assert paths.between(a, b) == pytest.approx(want, rel=1e-12, abs=1e-12)


def test_pnp_measures_a_revisit_that_depth_noise_moves_in_a_3d_fit() -> None:
    """A revisit seen from the same spot (frames 5 and 125: one image, one pose), each side's map depths with
    10 % noise of their own: the 3-D-3-D Sim(3) moves its translation with that noise; PnP of the old points at
    their pixels in the new frame does not (a depth error slides a point along its ray, which the nearby new
    camera sees at nearly the same pixel). Baseline: the same verification without `pnp_refine`."""
    vocab = train_vocabulary([image(k) for k in range(0, 120, 8)], words=64, seed=0)
    u, v = np.meshgrid(np.arange(4, W - 4, GRID), np.arange(4, H - 4, GRID))
    xy = np.c_[u.ravel(), v.ravel()].astype(float)
    noisy = {f: DEPTH * (1.0 + 0.1 * np.random.default_rng(f).normal(size=len(xy))) for f in (5, 125)}
    errors = {}
    for refine in (False, True):
        cfg = LoopConfig(classical=True, min_inliers=30, pnp_refine=refine)
        det = ClassicalDetector(cfg, INTR, vocab)
        for f in (5, 125):
            det.observe(f, image(f))
            assert det._describe(f)
        ver = det.verify(5, 125, lambda f: (xy, noisy[f]))
        assert ver.constraint is not None, ver.reason
        c = ver.constraint
        errors[refine] = (float(np.linalg.norm(c.translation)), rotation_angle_deg(c.rotation))
    assert errors[False][0] > 0.05  # the noise is real: the Sim(3) camera sits that far off (units; depth 8)
    assert errors[True][0] <= 0.5 * errors[False][0], errors
    assert errors[True][1] <= 0.5 * errors[False][1], errors


def test_a_loop_s_summary_is_strict_json() -> None:
    """A loop measured where the map had no keyframe step (disagreement in steps: inf) still writes valid
    JSON to metrics.json (null), with its measurement (rotation, translation)."""
    import json

    from dinovo_slam.loop.closer import AcceptedLoop
    from dinovo_slam.types import LoopConstraint

    c = LoopConstraint(3, 90, np.eye(3), np.array([0.5, 0.0, 0.1]), 1.02, 40, "classical")
    loop = AcceptedLoop(c, 0.5, 0.2, 1.0, disagreement=dict(disagreement_steps=float("inf"), disagreement_deg=0.4,
                                                            frame_i_retired=True))
    out = json.loads(json.dumps(loop.as_dict(2.0), allow_nan=False))
    assert out["disagreement_steps"] is None and out["disagreement_deg"] == 0.4
    assert out["translation"] == [0.5, 0.0, 0.1] and out["correction_m"] == 0.4
