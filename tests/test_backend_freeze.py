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


def feed(sim, active: int | None, every: int = EVERY, rebuild: bool = True) -> IsamBackend:
    be = IsamBackend(BackendConfig(retire_by_rebuild=rebuild), sim.intrinsics)
    for k, b in enumerate(sim.batches):
        be.add(b)
        frames = be.frame_ids()
        if active is not None and k % every == 0 and len(frames) > active:
            be.retire_before(frames[-active])
    return be


@pytest.mark.parametrize("rebuild,compact", [(True, False), (True, True), (False, False)],
                         ids=["by-rebuild", "by-rebuild-compacted", "by-removal"])
def test_retiring_keeps_every_frame_and_point_and_bounds_the_graph(long_sim, rebuild, compact, monkeypatch):
    import dinovo_slam.backend.isam_backend as isam_backend

    monkeypatch.setattr(isam_backend, "COMPACT_RATIO", 0.0 if compact else 2.0)
    full, small = feed(long_sim, None), feed(long_sim, ACTIVE, rebuild=rebuild)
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


def _yaw_shift(deg: float, t: tuple[float, float, float]) -> np.ndarray:
    a = np.radians(deg)
    S = np.eye(4)
    S[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    S[:3, 3] = t
    return S


def test_the_retired_map_keeps_the_relative_poses_it_retired_with(long_sim):
    """A loop correction's pose graph reads the retired map's edges from `pose_graph_edges`: what was measured
    when each frame retired, never what an earlier correction made of it (the estimate would bake that in),
    and in the units of the structure as it is now (a re-seed's scale is accumulated)."""
    be = feed(long_sim, ACTIVE)
    edges = be.pose_graph_edges()
    frames = be.frame_ids()
    retired = [f for f in frames if be.is_retired(f)]
    assert sorted(a for a, _ in edges) == retired  # one edge per retired frame, to its successor
    a, b = retired[3], retired[4]
    measured = np.linalg.inv(be.pose_wc(a)) @ be.pose_wc(b)
    np.testing.assert_allclose(edges[(a, b)], measured, atol=1e-12)
    # a correction that bends the retired map (frame a alone turned and moved) and scales its structure x1.5
    bent = {a: _yaw_shift(5.0, (0.3, 0.0, -0.2)) @ be.pose_wc(a)}
    be.reseed(bent, {f: 1.5 for f in frames})
    now = np.linalg.inv(be.pose_wc(a)) @ be.pose_wc(b)
    assert np.linalg.norm(now[:3, 3] - measured[:3, 3]) > 0.1  # the estimate carries the bend ...
    expected = measured.copy()
    expected[:3, 3] *= 1.5  # ... the edge does not: the measured pose, in the 1.5x structure's units
    np.testing.assert_allclose(be.pose_graph_edges()[(a, b)], expected, atol=1e-12)


def test_a_prior_from_a_retired_frame_follows_it_when_a_reseed_moves_it(long_sim):
    be = feed(long_sim, ACTIVE)
    frames = be.frame_ids()
    i, j = frames[0], frames[-1]
    wanted = np.linalg.inv(be.pose_wc(i)) @ be.pose_wc(j)
    be.add_pose_constraint(i, j, wanted, (1e-4, 1e-4))
    shift = _yaw_shift(20.0, (2.0, 0.0, -1.0))  # the whole map moved by a loop correction
    be.reseed({f: shift @ be.pose_wc(f) for f in frames})
    got = np.linalg.inv(be.pose_wc(i)) @ be.pose_wc(j)
    # a prior left at frame i's old pose drags j back (measured without re-centring: 10.4 off); re-centred,
    # nothing moves
    assert np.linalg.norm(got[:3, 3] - wanted[:3, 3]) < 0.01


def test_a_constraint_between_active_frames_survives_the_retirement_of_one(long_sim):
    be = feed(long_sim, None)
    frames = be.frame_ids()
    i, j = frames[5], frames[-1]
    wanted = np.linalg.inv(be.pose_wc(i)) @ be.pose_wc(j)
    wanted[:3, 3] += (0.3, 0.0, 0.0)
    be.add_pose_constraint(i, j, wanted, (1e-4, 1e-4))
    assert be.retire_before(frames[-ACTIVE]) > 0 and be.is_retired(i) and not be.is_retired(j)
    shift = _yaw_shift(-15.0, (-1.0, 0.5, 3.0))
    be.reseed({f: shift @ be.pose_wc(f) for f in frames})
    got = np.linalg.inv(be.pose_wc(i)) @ be.pose_wc(j)
    assert np.linalg.norm(got[:3, 3] - wanted[:3, 3]) < 0.5 * 0.3  # still pulled 0.3 along i's x (dropped: 0)


def test_points_w_reads_frozen_and_optimised_points_like_point_w(long_sim):
    be = feed(long_sim, ACTIVE)
    ids = be.landmark_ids()
    frozen = be.is_frozen(ids)
    assert 0 < frozen.sum() < len(ids)
    pick = [*np.asarray(ids)[frozen][::7].tolist(), *np.asarray(ids)[~frozen][::7].tolist(), 10**9]
    got = be.points_w(pick)
    np.testing.assert_allclose(got[:-1], np.array([be.point_w(p) for p in pick[:-1]]), atol=1e-12)
    assert np.isnan(got[-1]).all()  # not in the map
    # a re-seed that moves and rescales retired hosts: the flat table of frozen points is rebuilt
    frames = be.frame_ids()
    moved = {f: be.pose_wc(f) @ np.diag([1.0, 1.0, 1.0, 1.0]) for f in frames}
    for f in frames[:10]:
        moved[f][:3, 3] += [0.5, 0.0, 0.2]
    be.reseed(moved, {f: 1.3 for f in frames[:10]})
    again = be.points_w(pick)
    np.testing.assert_allclose(again[:-1], np.array([be.point_w(p) for p in pick[:-1]]), atol=1e-12)
    assert np.abs(again[:-1] - got[:-1]).max() > 0.1  # it did move them


def test_a_loop_factor_can_be_removed_after_its_frames_retire(long_sim):
    """The loop closer removes a loop by the factor indices it got back; a retirement in between turns the
    constraint into a prior (removed as that) or takes it out with its frames (nothing left to remove)."""
    be = feed(long_sim, None)
    frames = be.frame_ids()
    rel = lambda a, b: np.linalg.inv(be.pose_wc(a)) @ be.pose_wc(b)  # noqa: E731
    one_end = be.add_pose_constraint(frames[5], frames[-1], rel(frames[5], frames[-1]), (0.01, 0.01))
    both = be.add_pose_constraint(frames[2], frames[6], rel(frames[2], frames[6]), (0.01, 0.01))
    be.retire_before(frames[-ACTIVE])
    n = be.stats()["factors"]
    be.remove_factors(one_end)  # the prior it became
    assert be.stats()["factors"] == n - 1
    be.remove_factors(both)  # left with its frames
    assert be.stats()["factors"] == n - 1
    with pytest.raises(ValueError, match="no such factor"):
        be.remove_factors([10**9])


def test_a_pose_constraint_is_rescaled_with_the_map_by_a_reseed(long_sim):
    """A Sim(3) correction that doubles the map's scale doubles the relative translation a kept constraint
    asks for; left as measured, the constraint would pull its frames back to half the distance."""
    be = feed(long_sim, None)
    frames = be.frame_ids()
    i, j = frames[3], frames[-1]
    measured = np.linalg.inv(be.pose_wc(i)) @ be.pose_wc(j)
    be.add_pose_constraint(i, j, measured, (1e-4, 1e-4))
    origin = be.pose_wc(frames[0])[:3, 3]
    doubled = {}
    for f in frames:
        T = be.pose_wc(f).copy()
        T[:3, 3] = origin + 2.0 * (T[:3, 3] - origin)
        doubled[f] = T
    be.reseed(doubled, {f: 2.0 for f in frames})
    got = np.linalg.inv(be.pose_wc(i)) @ be.pose_wc(j)
    ratio = np.linalg.norm(got[:3, 3]) / np.linalg.norm(measured[:3, 3])
    assert abs(ratio - 2.0) < 0.02, ratio  # the unscaled constraint holds it at 1.00x (measured)


def test_a_kept_loop_is_converted_to_the_units_of_the_rescaled_map():
    from dinovo_slam.loop.closer import in_current_units
    from dinovo_slam.types import LoopConstraint

    c = LoopConstraint(3, 90, np.eye(3), np.array([1.0, 0.0, 2.0]), 1.1, 50, "classical", scale_i=1.0, scale_j=2.0)
    now = in_current_units(c, {3: 1.5, 90: 2.0})  # frame 3's structure scaled x1.5 since, frame 90's not
    np.testing.assert_allclose(now.translation, [1.5, 0.0, 3.0])
    assert now.scale == pytest.approx(1.1 * 1.5)  # p_i = s R p_j + t: i's side grew x1.5
    assert in_current_units(c, {3: 1.0, 90: 2.0}) is c


def _bent(poses: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """A correction of the kind a pose graph gives: the map shifted and bent a little more at each frame."""
    out = {}
    for k, (f, T) in enumerate(sorted(poses.items())):
        c, s = np.cos(0.004 * k), np.sin(0.004 * k)
        B = np.eye(4)
        B[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
        B[:3, 3] = [0.8, -0.3, 0.01 * k]
        out[f] = B @ T
    return out


def test_a_reseed_that_retires_builds_the_map_a_retirement_then_the_reseed_builds(long_sim):
    """`reseed(retire_before=b)` (backend.retire_with_correction) does the retirement's work in the re-seed's
    own rebuild: the same frames retire, the same landmarks freeze, the same factors stay, and the map lands
    where a retirement followed by the re-seed puts it, with one batch elimination less. Were the
    retirement's anchors left at their uncorrected poses, they would hold the region ~1 unit back."""
    results = {}
    for fold in (False, True):
        be = feed(long_sim, ACTIVE)
        be.refine(3)
        frames = be.frame_ids()
        new = _bent({f: be.pose_wc(f) for f in frames})
        n_records = len(be.records)
        if fold:
            be.reseed(new, retire_before=frames[-ACTIVE])
        else:
            be.retire_before(frames[-ACTIVE])
            be.reseed(new)
        results[fold] = (be, new, [r.kind for r in be.records[n_records:]])
    (a, new, kinds_a), (b, _, kinds_b) = results[False], results[True]
    assert "retire" in kinds_a and "retire" not in kinds_b
    assert len([k for k in kinds_b if k == "reseed"]) == len([k for k in kinds_a if k == "reseed"])
    sa, sb = a.stats(), b.stats()
    for key in ("frames", "retired_frames", "frozen_landmarks", "landmarks", "factors"):
        assert sa[key] == sb[key], key
    assert sb["retirements_in_reseed"] == 1
    # the two start their Gauss-Newton steps from seeds 0.02 apart (the retirement re-balances the region
    # before the re-seed in one, not in the other): converged, they are the same map
    a.refine(4)
    b.refine(4)
    ea, eb = a.estimate(), b.estimate()
    assert np.array_equal(ea.point_ids, eb.point_ids)
    moved = 0.8  # the correction moves every frame by the shift at least
    gap = max(np.linalg.norm(ea.poses_wc[f][:3, 3] - eb.poses_wc[f][:3, 3]) for f in ea.poses_wc)
    assert gap < 1e-3 * moved
    assert np.median(np.linalg.norm(ea.points_w - eb.points_w, axis=1)) < 1e-3 * moved
