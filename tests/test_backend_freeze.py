"""Retiring old frames (IsamBackend.retire_before): iSAM2 keeps only the active region, nothing is lost, frozen
points move with their host frames, and constraints to retired frames still act (synthetic hand-over with
known geometry, dinovo_slam.backend.simulate)."""
from __future__ import annotations

import numpy as np
import pytest

from dinovo_slam.backend import IsamBackend
from dinovo_slam.backend.simulate import simulate_handover
from dinovo_slam.config import BackendConfig

from test_backend import single_edge_batch

ACTIVE, EVERY = 15, 10


@pytest.fixture(scope="module")
def long_sim():
    return simulate_handover(60, 30, 6, pixel_noise=0.3, depth_range=(3.0, 12.0), step=0.4, seed=11)


def feed(sim, active: int | None, every: int = EVERY) -> IsamBackend:
    be = IsamBackend(BackendConfig(), sim.intrinsics)
    for k, b in enumerate(sim.batches):
        be.add(b)
        frames = be.frame_ids()
        if active is not None and k % every == 0 and len(frames) > active:
            be.retire_before(frames[-active])
    return be


def test_retiring_keeps_every_frame_and_point_and_bounds_the_graph(long_sim):
    full, small = feed(long_sim, None), feed(long_sim, ACTIVE)
    s_full, s_small = full.stats(), small.stats()
    assert s_small["retired_frames"] >= len(long_sim.frame_ids) - ACTIVE - EVERY
    assert s_small["frames"] <= ACTIVE + EVERY  # iSAM2 holds the active region only
    assert s_small["factors"] < 0.5 * s_full["factors"]
    # every frame and landmark is still in the map, at a sensible place
    assert small.frame_ids() == full.frame_ids()
    assert small.landmark_ids() == full.landmark_ids()
    est = small.estimate()
    truth = np.array([long_sim.points_w[int(p)] for p in est.point_ids])
    err = np.linalg.norm(est.points_w - truth, axis=1)
    spread = np.linalg.norm(truth - truth.mean(0), axis=1)  # the trivial map: every point at the centroid
    assert np.median(err) < 0.5 * np.median(spread)
    path = np.array([long_sim.poses_wc[f][:3, 3] for f in long_sim.frame_ids])
    pos_err = max(np.linalg.norm(est.poses_wc[f][:3, 3] - long_sim.poses_wc[f][:3, 3]) for f in est.poses_wc)
    assert pos_err < 0.1 * float(np.linalg.norm(path[-1] - path[0]))  # the constant-position baseline: 100 %


def test_retired_frames_and_frozen_points_move_with_a_reseed(long_sim):
    be = feed(long_sim, None)
    be.refine(2)
    before = be.estimate()
    frames = be.frame_ids()
    assert be.retire_before(frames[-ACTIVE]) == len(frames) - ACTIVE
    after = be.estimate()
    assert np.array_equal(before.point_ids, after.point_ids)
    is_frozen = be.is_frozen(before.point_ids)
    assert is_frozen.sum() > 0.5 * is_frozen.size
    moved = np.linalg.norm(after.points_w - before.points_w, axis=1)
    assert moved[is_frozen].max() < 1e-9  # frozen where they were
    driven = np.linalg.norm(long_sim.poses_wc[frames[-1]][:3, 3])
    assert moved.max() < 5e-3 * driven  # the active region re-balances a little (its old observations left)
    # a Sim(3) re-seed moves retired frames exactly, and frozen points with them, scaled
    pid = int(np.array(before.point_ids)[is_frozen][0])
    host = int(next(f for f in frames if be.is_retired(f) and pid in set(be._frozen_by_host[f][0].tolist())))
    T_old, p_old = be.pose_wc(host), be.point_w(pid)
    shift = np.eye(4)
    shift[:3, 3] = (1.0, -2.0, 0.5)
    be.reseed({f: shift @ be.pose_wc(f) for f in frames}, {f: 1.5 for f in frames})
    np.testing.assert_allclose(be.pose_wc(host), shift @ T_old, atol=1e-12)
    p_c = (p_old - T_old[:3, 3]) @ T_old[:3, :3]
    np.testing.assert_allclose(be.point_w(pid), (shift @ T_old)[:3, :3] @ (1.5 * p_c) + (shift @ T_old)[:3, 3],
                               atol=1e-9)


def test_edges_to_frozen_landmarks_and_retired_frames_are_skipped_and_counted(long_sim):
    be = feed(long_sim, ACTIVE)
    ids = be.landmark_ids()
    pid = next(p for p, f in zip(ids, be.is_frozen(ids)) if f)
    host = be._frozen_host[pid]
    frames = be.frame_ids()
    newest, oldest = frames[-1], frames[0]
    s0 = be.stats()
    be.add(single_edge_batch(pid, host, newest, (100.0, 100.0)))
    assert be.stats()["edges_to_frozen"] == s0["edges_to_frozen"] + 1 and be.is_frozen([pid]).all()
    live = next(p for p, f in zip(ids, be.is_frozen(ids)) if not f)
    s0 = be.stats()
    be.add(single_edge_batch(live, be._landmarks[live][0], oldest, (100.0, 100.0)))  # a retired target
    s1 = be.stats()
    assert s1["edges_to_retired"] == s0["edges_to_retired"] + 1 and s1["factors"] == s0["factors"]


def test_a_constraint_to_a_retired_frame_moves_the_active_one(long_sim):
    be = feed(long_sim, ACTIVE)
    frames = be.frame_ids()
    i, j = frames[0], frames[-1]
    assert be.is_retired(i) and not be.is_retired(j)
    T_i, T_j = be.pose_wc(i), be.pose_wc(j)
    wanted = np.linalg.inv(T_i) @ T_j
    wanted[:3, 3] += (0.3, 0.0, 0.0)  # frame j 0.3 further along x in frame i
    be.add_pose_constraint(i, j, wanted, (1e-4, 1e-4))
    got = np.linalg.inv(be.pose_wc(i)) @ be.pose_wc(j)
    np.testing.assert_allclose(be.pose_wc(i), T_i)  # the retired end stays
    # the active end moves most of the way (the window's anchors and data resist)
    assert np.linalg.norm(got[:3, 3] - wanted[:3, 3]) < 0.5 * 0.3
    with pytest.raises(ValueError, match="both frames are retired"):
        be.add_pose_constraint(frames[0], frames[1], np.eye(4), (0.1, 0.1))


def test_retiring_nothing_changes_nothing(long_sim):
    be = feed(long_sim, None)
    n_factors = be.stats()["factors"]
    assert be.retire_before(be.frame_ids()[0]) == 0
    assert be.stats()["factors"] == n_factors and be.stats()["retired_frames"] == 0
