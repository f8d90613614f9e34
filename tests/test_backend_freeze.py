"""Freezing old landmarks (IsamBackend.freeze_before): bounded graph, nothing lost, points still move with
their host frames (synthetic hand-over with known geometry, dinovo_slam.backend.simulate)."""
from __future__ import annotations

import numpy as np
import pytest

from dinovo_slam.backend import IsamBackend
from dinovo_slam.backend.simulate import simulate_handover
from dinovo_slam.config import BackendConfig

from test_backend import single_edge_batch


@pytest.fixture(scope="module")
def long_sim():
    return simulate_handover(60, 30, 6, pixel_noise=0.3, depth_range=(3.0, 12.0), step=0.4, seed=11)


def feed(sim, active: int | None, every: int = 10) -> IsamBackend:
    be = IsamBackend(BackendConfig(), sim.intrinsics)
    for k, b in enumerate(sim.batches):
        be.add(b)
        frames = be.frame_ids()
        if active is not None and k % every == 0 and len(frames) > active:
            be.freeze_before(frames[-active])
    return be


def test_freeze_keeps_every_point_and_bounds_the_graph(long_sim):
    full, frozen = feed(long_sim, None), feed(long_sim, 15)
    s_full, s_frozen = full.stats(), frozen.stats()
    assert s_frozen["frozen_landmarks"] > 0.5 * len(full.landmark_ids())
    # every landmark is still in the map, at a sensible place
    assert frozen.landmark_ids() == full.landmark_ids()
    est, ref = frozen.estimate(), full.estimate()
    assert np.array_equal(est.point_ids, ref.point_ids)
    truth = np.array([long_sim.points_w[int(p)] for p in est.point_ids])
    err = np.linalg.norm(est.points_w - truth, axis=1)
    spread = np.linalg.norm(truth - truth.mean(0), axis=1)  # the trivial map: every point at the centroid
    assert np.median(err) < 0.5 * np.median(spread)
    # the optimised graph holds the active region and a pose chain: far fewer factors than the full one
    assert s_frozen["factors"] < 0.5 * s_full["factors"]
    assert s_frozen["chain_factors"] >= s_frozen["frames"] - 15 - 10  # all but the active ones (last freeze)


def test_frozen_points_do_not_move_when_frozen_and_follow_their_host(long_sim):
    be = feed(long_sim, None)
    be.refine(2)  # converged: the chain's measurements are then the optimum the removed factors held
    before = be.estimate()
    frames = be.frame_ids()
    n = be.freeze_before(frames[-15])
    assert n > 0
    after = be.estimate()
    assert np.array_equal(before.point_ids, after.point_ids)
    moved = np.linalg.norm(after.points_w - before.points_w, axis=1)
    is_frozen = be.is_frozen(before.point_ids)
    assert is_frozen.sum() == n
    # the chain holds the old frames where they were; the newest re-balance a little (the removed factors'
    # pull on them is gone): below 0.2 % of the distance driven
    assert moved[is_frozen].max() < 5e-3
    assert moved.max() < 2e-3 * np.linalg.norm(long_sim.poses_wc[frames[-1]][:3, 3])
    frozen = np.array(before.point_ids)[is_frozen]
    # a Sim(3) re-seed moves and scales a frozen point with its host frame
    pid = int(frozen[0])
    host = be._frozen[pid][0]
    T_old = be.pose_wc(host)
    p_old = be.point_w(pid)
    shift = np.eye(4)
    shift[:3, 3] = (1.0, -2.0, 0.5)
    be.reseed({f: shift @ be.pose_wc(f) for f in frames}, {f: 1.5 for f in frames})
    T_now = be.pose_wc(host)  # the re-seeded map re-converges (the scale prior pulls back): where it is now
    assert np.linalg.norm(T_now[:3, 3] - T_old[:3, 3]) > 1.0
    p_c_old = (p_old - T_old[:3, 3]) @ T_old[:3, :3]
    assert np.allclose(be.point_w(pid), T_now[:3, :3] @ (1.5 * p_c_old) + T_now[:3, 3], atol=1e-9)


def test_an_edge_to_a_frozen_landmark_is_skipped_and_counted(long_sim):
    be = feed(long_sim, 15)
    ids = be.landmark_ids()
    pid = next(p for p, f in zip(ids, be.is_frozen(ids)) if f)
    host = be._frozen[pid][0]
    newest = be.frame_ids()[-1]
    be.add(single_edge_batch(pid, host, newest, (100.0, 100.0)))
    assert be.stats()["edges_to_frozen"] == 1
    assert be.is_frozen([pid]).all()


def test_freezing_nothing_changes_nothing(long_sim):
    be = feed(long_sim, None)
    n_factors = be.stats()["factors"]
    assert be.freeze_before(be.frame_ids()[0]) == 0
    assert be.stats()["factors"] == n_factors
