"""A loop correction that moves iSAM2's active region as one similarity is applied as a change of world frame
(backend.rigid_correction_steps, IsamBackend._regauge): the same map as a re-seed up to that similarity,
without rebuilding iSAM2 (synthetic hand-over with known geometry, dinovo_slam.backend.simulate)."""
from __future__ import annotations

import numpy as np
import pytest

from dinovo_slam.backend import IsamBackend
from dinovo_slam.backend.rigid_fit import Similarity, fit_similarity
from dinovo_slam.backend.simulate import simulate_handover
from dinovo_slam.config import BackendConfig

ACTIVE, EVERY = 15, 10


def _rot(axis: int, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = [a for a in range(3) if a != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _turn_about(T: np.ndarray, R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    out = T.copy()
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = R @ (T[:3, 3] - centre) + centre
    return out


G = Similarity(1.3, _rot(1, 25.0), np.array([2.0, -1.0, 0.5]))  # a loop correction's motion of the region


@pytest.fixture(scope="module")
def sim():
    return simulate_handover(60, 30, 6, pixel_noise=0.3, depth_range=(3.0, 12.0), step=0.4, seed=11)


def feed(sim, rigid_steps: float) -> IsamBackend:
    be = IsamBackend(BackendConfig(rigid_correction_steps=rigid_steps), sim.intrinsics)
    for k, b in enumerate(sim.batches):
        be.add(b)
        frames = be.frame_ids()
        if k % EVERY == 0 and len(frames) > ACTIVE:
            be.retire_before(frames[-ACTIVE])
    return be


def _correction(be: IsamBackend) -> tuple[dict[int, np.ndarray], dict[int, float]]:
    """The region moves by G; the retired map by G and, further back, by a growing extra turn (a loop's
    correction bends the old map most)."""
    frames = be.frame_ids()
    active = [f for f in frames if not be.is_retired(f)]
    poses, scales = {}, {}
    pivot = G.pose(be.pose_wc(active[0]))[:3, 3]
    for f in frames:
        T = G.pose(be.pose_wc(f))
        if be.is_retired(f):  # turned about the region's oldest frame, the more the older
            T = _turn_about(T, _rot(1, 0.2 * (active[0] - f)), pivot)
        poses[f], scales[f] = T, G.s
    return poses, scales


def test_fit_similarity_recovers_a_similarity_and_measures_a_bend():
    rng = np.random.default_rng(0)
    old = {}
    for f in range(20):
        T = np.eye(4)
        T[:3, :3] = _rot(1, 3.0 * f)
        T[:3, 3] = (0.5 * f, 0.0, 0.1 * rng.standard_normal())
        old[f] = T
    fit = fit_similarity(old, {f: G.pose(T) for f, T in old.items()}, {f: G.s for f in old})
    np.testing.assert_allclose(fit.similarity.R, G.R, atol=1e-12)
    np.testing.assert_allclose(fit.similarity.t, G.t, atol=1e-12)
    assert abs(fit.similarity.s - G.s) < 1e-12 and fit.steps < 1e-9 and fit.deg < 1e-5
    bent = {f: G.pose(T) for f, T in old.items()}
    for f in range(10, 20):  # the newer half turned 5 degrees more about the 10th frame
        bent[f] = _turn_about(bent[f], _rot(1, 5.0), bent[10][:3, 3])
    fit = fit_similarity(old, bent, {f: G.s for f in old})
    assert fit.steps > 0.1 and fit.deg > 1.0  # a similarity cannot explain it
    held = fit_similarity(old, bent, {f: G.s for f in old}, anchor=[0, 1])  # the one that moves 0 and 1
    np.testing.assert_allclose(held.similarity.R, G.R, atol=1e-12)
    np.testing.assert_allclose(held.similarity.t, G.t, atol=1e-12)
    assert held.deg > 4.9 and held.steps > fit.steps  # the bend is all at the newer end
    np.testing.assert_allclose(G.inverse().pose(G.pose(old[3])), old[3], atol=1e-12)


def test_a_rigid_correction_changes_the_world_frame_and_gives_the_re_seeds_map(sim):
    reseeded, regauged = feed(sim, 0.0), feed(sim, 1.0)
    frames = reseeded.frame_ids()
    before = reseeded.poses_wc(frames)
    for be in (reseeded, regauged):
        poses, scales = _correction(be)
        be.reseed(poses, scales)
    assert reseeded.stats()["corrections_reseeded"] == 1 and reseeded.stats()["corrections_regauged"] == 0
    s = regauged.stats()
    assert s["corrections_regauged"] == 1 and s["corrections_reseeded"] == 0
    assert not any(r.kind == "reseed" for r in regauged.records)  # iSAM2 was not rebuilt
    assert regauged.frame_ids() == frames
    a, b = reseeded.poses_wc(frames), regauged.poses_wc(frames)
    fit = fit_similarity(b, a, None)  # one similarity takes the regauged map onto the re-seeded one: G
    assert abs(fit.similarity.s - G.s) < 0.01 and np.allclose(fit.similarity.R, G.R, atol=1e-3)
    err = max(np.linalg.norm(fit.similarity.pose(b[f])[:3, 3] - a[f][:3, 3]) for f in frames)
    # to within the re-seed's own settling of the region; the correction without the retired map's bend
    # (every frame moved by G alone) is off by the bend
    bend = max(np.linalg.norm(G.pose(before[f])[:3, 3] - a[f][:3, 3]) for f in frames)
    assert err < 0.05 * bend, (err, bend)
    ids = reseeded.landmark_ids()
    assert regauged.landmark_ids() == ids
    pa, pb = reseeded.points_w(ids), regauged.points_w(ids)
    pb = fit.similarity.s * pb @ fit.similarity.R.T + fit.similarity.t
    frozen = reseeded.is_frozen(ids)
    assert frozen.sum() > 0.5 * frozen.size
    # frozen points moved with their hosts (and scaled with them)
    assert np.abs(pb[frozen] - pa[frozen]).max() < 0.05 * bend


def test_a_bent_region_is_re_seeded(sim):
    be = feed(sim, 1.0)
    frames = be.frame_ids()
    active = [f for f in frames if not be.is_retired(f)]
    poses = {f: be.pose_wc(f) for f in frames}
    pivot = poses[active[len(active) // 2]][:3, 3]
    for f in active[len(active) // 2:]:  # the region's newer half turned 10 degrees about its middle
        T = poses[f].copy()
        T[:3, :3] = _rot(1, 10.0) @ T[:3, :3]
        T[:3, 3] = _rot(1, 10.0) @ (T[:3, 3] - pivot) + pivot
        poses[f] = T
    be.reseed(poses)
    s = be.stats()
    assert s["corrections_reseeded"] == 1 and s["corrections_regauged"] == 0
    assert s["correction_fits"][0]["deg"] > 2.0


def test_a_prior_from_a_retired_frame_follows_it_and_a_loop_stays_removable(sim):
    """The prior a constraint to a retired frame became is re-centred (a new factor, one update) when the
    change of world frame moves that frame; the handle the loop closer holds still removes it."""
    be = feed(sim, 1.0)
    frames = be.frame_ids()
    i, j = frames[0], frames[-1]
    assert be.is_retired(i) and not be.is_retired(j)
    wanted = np.linalg.inv(be.pose_wc(i)) @ be.pose_wc(j)
    ids = be.add_pose_constraint(i, j, wanted, (1e-4, 1e-4))
    poses = {f: G.pose(be.pose_wc(f)) for f in frames}
    shift = np.eye(4)
    shift[:3, 3] = (0.0, 0.0, 0.8)  # the oldest retired frames moved 0.8 further (the loop's correction)
    for f in frames[:5]:
        poses[f] = shift @ poses[f]
    be.reseed(poses, {f: G.s for f in frames})
    assert be.stats()["corrections_regauged"] == 1
    got = np.linalg.inv(be.pose_wc(i)) @ be.pose_wc(j)
    # j followed i (left as it was, the prior would hold j 0.8 / 1.3 off in the region's units)
    assert np.linalg.norm(got[:3, 3] - wanted[:3, 3]) < 0.5 * 0.8 / G.s
    n = be.stats()["factors"]
    be.remove_factors(ids)
    assert be.stats()["factors"] == n - 1


def test_the_loop_of_a_rigid_correction_goes_in_as_a_constraint(sim):
    be = feed(sim, 1.0)
    frames = be.frame_ids()
    i, j = frames[0], frames[-1]
    wanted = np.linalg.inv(be.pose_wc(i)) @ be.pose_wc(j)  # measured on the map before the correction
    wanted[:3, 3] += (0.3, 0.0, 0.0)  # frame j 0.3 further along x in frame i
    poses = {f: G.pose(be.pose_wc(f)) for f in frames}
    ids = be.reseed(poses, {f: G.s for f in frames}, [(i, j, wanted, (1e-4, 1e-4), False)])
    assert len(ids) == 1 and be.stats()["corrections_regauged"] == 1
    got = np.linalg.inv(be.pose_wc(i)) @ be.pose_wc(j)
    # j moves most of the 0.3 towards the loop (the region's anchors and data resist; without it: 0.3 off)
    assert np.linalg.norm(got[:3, 3] - wanted[:3, 3]) < 0.5 * 0.3
