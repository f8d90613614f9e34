"""The iSAM2 backend against known answers: a synthetic frontend hand-over (dinovo_slam.backend.simulate)."""
from __future__ import annotations

import subprocess
import sys

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from dinovo_slam.backend import BackendError, IsamBackend
from dinovo_slam.backend import factors as F
from dinovo_slam.backend import isam_backend
from dinovo_slam.backend.simulate import simulate_handover
from dinovo_slam.config import BackendConfig
from dinovo_slam.types import FactorBatch


def make(sim, **cfg) -> tuple[IsamBackend, list[list[int]]]:
    be = IsamBackend(BackendConfig(**cfg), sim.intrinsics)
    return be, [be.add(b) for b in sim.batches]


def expected_landmarks(sim) -> set[int]:
    """Patches with at least two distinct target frames besides the host."""
    seen: dict[int, set[int]] = {}
    for b in sim.batches:
        for pid, t, h in zip(b.patch_ids.tolist(), b.target_frame.tolist(), b.host.tolist()):
            if t != h:
                seen.setdefault(pid, set()).add(t)
    return {p for p, ts in seen.items() if len(ts) >= 2}


def rot_err(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1.0) / 2.0, -1.0, 1.0)))


def single_edge_batch(pid: int, host: int, target: int, xy, weight=(1.0, 1.0), guesses=None) -> FactorBatch:
    b = FactorBatch.empty()
    b.host, b.patch_ids, b.target_frame = np.array([host]), np.array([pid]), np.array([target])
    b.target_xy, b.weight = np.array([xy], float), np.array([weight], float)
    b.pose_guesses_wc = guesses or {}
    return b


def lm_solve(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values) -> gtsam.Values:
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-16)
    params.setMaxIterations(200)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()


@pytest.fixture(scope="module")
def exact_sim():
    # non-contiguous frame ids; perturbed pose guesses (2 cm, 0.01 rad) and inverse depths (10 %)
    return simulate_handover(10, 20, 6, first_id=100, id_stride=3, seed=1)


@pytest.fixture(scope="module")
def exact_backend(exact_sim):
    be, idx = make(exact_sim)
    be.refine(3)
    return be, idx


# ---------------------------------------------------------------- known answer


def test_noise_free_scene_recovers_ground_truth(exact_sim, exact_backend):
    be, _ = exact_backend
    sim = exact_sim
    assert be.frame_ids() == sim.frame_ids
    assert set(be.landmark_ids()) == expected_landmarks(sim)
    assert 100 <= len(be.landmark_ids()) <= 200
    # guesses were off by centimetres; the first two are exact, so gauge and scale are the true ones
    assert max(np.linalg.norm(sim.guesses_wc[f][:3, 3] - sim.poses_wc[f][:3, 3]) for f in sim.frame_ids) > 0.01
    for f in sim.frame_ids:
        T = be.pose_wc(f)
        assert np.linalg.norm(T[:3, 3] - sim.poses_wc[f][:3, 3]) < 1e-3, f
        assert rot_err(T[:3, :3], sim.poses_wc[f][:3, :3]) < 1e-4, f
    est = be.estimate()
    assert est.points_w.shape == (len(est.point_ids), 3) and est.point_rgb.shape == (len(est.point_ids), 3)
    err = np.array([np.linalg.norm(p - sim.points_w[int(i)]) for p, i in zip(est.points_w, est.point_ids)])
    hosts = {int(p): int(h) for b in sim.batches for p, h in zip(b.new_patch_ids, b.new_patch_host)}
    depth = np.array([np.linalg.norm(sim.points_w[int(i)] - sim.poses_wc[hosts[int(i)]][:3, 3])
                      for i in est.point_ids])
    assert np.median(err) < 1e-3
    assert np.all(err < 1e-3 * depth)  # the weak landmark prior biases low-parallax points slightly
    assert set(est.poses_wc) == set(sim.frame_ids)
    assert np.allclose(est.poses_wc[103], be.pose_wc(103))
    # colours travel with the patches
    rgb = {int(p): c for b in sim.batches for p, c in zip(b.new_patch_ids, b.new_patch_rgb)}
    assert all((est.point_rgb[k] == rgb[int(i)]).all() for k, i in enumerate(est.point_ids))
    # inverse depths in the host frame, for the frontend
    pid = int(est.point_ids[0])
    host = next(int(b.new_patch_host[k]) for b in sim.batches for k in range(len(b.new_patch_ids))
                if int(b.new_patch_ids[k]) == pid)
    Th = sim.poses_wc[host]
    z = (Th[:3, :3].T @ (sim.points_w[pid] - Th[:3, 3]))[2]
    assert be.inv_depths([pid])[pid] == pytest.approx(1.0 / z, rel=1e-4)


def test_one_update_per_batch_and_indices(exact_sim, exact_backend):
    be, idx = exact_backend
    st = be.stats()
    inserted = [i for i in idx if i]
    assert st["batch_updates"] == len(inserted) == len(be.update_times)
    flat = [h for i in idx for h in i]
    assert flat == list(range(len(flat)))  # iSAM2's own slots: appended, never reused
    assert st["factors"] == len(flat)
    graph, _ = be.factor_graph()
    assert graph.size() == len(flat)
    # per patch: prior + host observation + one factor per usable edge
    pid = be.landmark_ids()[0]
    hs = be.patch_factors(pid)
    n_edges = sum(int((b.patch_ids == pid).sum()) for b in exact_sim.batches)
    assert len(hs) == 2 + n_edges
    assert st["edges_inserted"] == sum(len(be.patch_factors(p)) - 2 for p in be.landmark_ids())


def test_gauge_and_scale_priors_fix_only_what_they_should():
    # the second frame's guess has the right distance from the first but a wrong direction (~6 mm off):
    # the scale prior holds the distance only, so the data pull the frame back onto the truth
    sim = simulate_handover(10, 20, 6, seed=2)
    T0, T1 = sim.poses_wc[0], sim.poses_wc[1]
    b = T1[:3, 3] - T0[:3, 3]
    side = np.cross(b, [0.0, 1.0, 0.0])
    side *= 0.02 * np.linalg.norm(b) / np.linalg.norm(side)
    wrong = b + side
    wrong *= np.linalg.norm(b) / np.linalg.norm(wrong)
    guess = T1.copy()
    guess[:3, 3] = T0[:3, 3] + wrong
    offset = np.linalg.norm(guess[:3, 3] - T1[:3, 3])
    for batch in sim.batches:
        if 1 in batch.pose_guesses_wc:
            batch.pose_guesses_wc[1] = guess
    be, _ = make(sim)
    be.refine(3)
    assert np.linalg.norm(be.pose_wc(0)[:3, 3] - T0[:3, 3]) < 1e-5  # gauge: tight
    assert np.linalg.norm(be.pose_wc(1)[:3, 3] - T1[:3, 3]) < 0.1 * offset  # direction from the data
    dist = np.linalg.norm(be.pose_wc(1)[:3, 3] - be.pose_wc(0)[:3, 3])
    assert dist == pytest.approx(np.linalg.norm(b), rel=1e-3)  # scale: the guesses' distance


# ---------------------------------------------------------------- same answer as a batch solve


def test_noisy_observations_match_batch_levenberg_marquardt():
    sim = simulate_handover(10, 15, 6, pixel_noise=1.0, depth_range=(3.0, 10.0), step=0.4,
                            weight_range=(0.3, 1.0), seed=3)
    be, _ = make(sim)
    be.refine(6)  # Gauss-Newton with robust re-weighting converges linearly near the end
    graph, initial = be.factor_graph()
    lm = lm_solve(graph, initial)
    mine = be.estimate()
    assert graph.error(lm) > 1.0  # noise: the solution is not the ground truth
    for f, T in mine.poses_wc.items():
        assert np.linalg.norm(T[:3, 3] - lm.atPose3(X(f)).translation()) < 1e-4
        assert rot_err(T[:3, :3], lm.atPose3(X(f)).rotation().matrix()) < 1e-5
    pts = np.array([lm.atPoint3(L(int(i))) for i in mine.point_ids])
    assert np.abs(mine.points_w - pts).max() < 1e-3
    vals = gtsam.Values()
    for f, T in mine.poses_wc.items():
        vals.insert(X(f), F.pose3(T))
    for p, i in zip(mine.points_w, mine.point_ids):
        vals.insert(L(int(i)), gtsam.Point3(p))
    assert graph.error(vals) == pytest.approx(graph.error(lm), rel=1e-6)


def test_incremental_estimate_is_close_before_refine():
    sim = simulate_handover(10, 15, 6, pixel_noise=0.0, depth_range=(3.0, 10.0), step=0.4, seed=4)
    be, _ = make(sim, relinearize_threshold=0.01, relinearize_skip=1)
    for f in sim.frame_ids:
        assert np.linalg.norm(be.pose_wc(f)[:3, 3] - sim.poses_wc[f][:3, 3]) < 5e-3


# ---------------------------------------------------------------- weights and robustness


def test_edges_below_min_weight_are_not_inserted(exact_sim):
    sim = simulate_handover(6, 10, 5, seed=5)
    b = sim.batches[0]
    b.weight = np.ones_like(b.weight)
    b.weight[0] = [0.04, 0.9]  # below min_weight 0.05 on one axis
    b.weight[1] = [0.25, 1.0]
    be = IsamBackend(BackendConfig(min_weight=0.05, pixel_sigma=2.0), sim.intrinsics)
    be.add(b)
    graph, _ = be.factor_graph()
    measured = {}
    for i in range(graph.size()):
        f = graph.at(i)
        if isinstance(f, gtsam.GenericProjectionFactorCal3_S2):
            measured[tuple(np.round(f.measured(), 9))] = f
    assert tuple(np.round(b.target_xy[0], 9)) not in measured
    f1 = measured[tuple(np.round(b.target_xy[1], 9))]
    assert np.allclose(f1.noiseModel().noise().sigmas(), [2.0 / 0.5, 2.0])  # sigma / sqrt(weight)
    st = be.stats()
    assert st["edges_below_min_weight"] == 1 and st["edges_inserted"] == b.num_edges - 1


def _outlier_batch(be, sim, shift=(40.0, -30.0)) -> tuple[FactorBatch, int]:
    """One extra observation of an existing landmark in a frame that saw it, displaced by `shift` px."""
    for b in sim.batches:
        for e in range(b.num_edges):
            pid, t = int(b.patch_ids[e]), int(b.target_frame[e])
            if pid in be.landmark_ids() and t != int(b.host[e]):
                return single_edge_batch(pid, int(b.host[e]), t, b.target_xy[e] + np.array(shift)), pid
    raise AssertionError("no edge")


def test_robust_kernel_limits_an_outlier(exact_sim):
    moves = {}
    for kind in ("huber", "cauchy", "none"):
        be, _ = make(exact_sim, robust=kind)
        be.refine(2)
        before = be.estimate()
        batch, pid = _outlier_batch(be, exact_sim)
        be.add(batch)
        be.refine(3)
        after = be.estimate()
        moves[kind] = max(np.linalg.norm(after.poses_wc[f][:3, 3] - before.poses_wc[f][:3, 3])
                          for f in before.poses_wc)
    # a 50 px outlier: Huber caps its pull at robust_k sigmas, Cauchy nearly ignores it
    assert moves["none"] > 0.03
    assert moves["huber"] < 0.2 * moves["none"]
    assert moves["cauchy"] < 0.01 * moves["none"]


def test_remove_factors_removes(exact_sim):
    be, idx = make(exact_sim)
    be.refine(5)  # converged
    before, n0 = be.estimate(), be.stats()["factors"]
    batch, pid = _outlier_batch(be, exact_sim, shift=(25.0, 25.0))
    new = be.add(batch)
    assert len(new) == 1 and be.stats()["factors"] == n0 + 1
    assert new[0] in be.patch_factors(pid)
    be.refine(2)
    moved = be.estimate()
    assert max(np.linalg.norm(moved.poses_wc[f][:3, 3] - before.poses_wc[f][:3, 3]) for f in before.poses_wc) > 1e-5
    be.remove_factors(new)
    assert be.stats()["factors"] == n0 and new[0] not in be.patch_factors(pid)
    be.refine(5)
    back = be.estimate()
    for f in before.poses_wc:
        assert np.allclose(back.poses_wc[f], before.poses_wc[f], atol=1e-8)
    assert np.allclose(back.points_w, before.points_w, atol=1e-7)
    # removing every factor of a patch removes the landmark itself
    victim = be.landmark_ids()[3]
    be.remove_factors(be.patch_factors(victim))
    assert victim not in be.landmark_ids() and victim not in be.estimate().point_ids
    assert be.factor_graph()[0].size() == be.stats()["factors"]
    with pytest.raises(ValueError, match="no such factor"):
        be.remove_factors(new)  # already gone


def test_pose_constraint(exact_sim):
    be, _ = make(exact_sim)
    be.refine(2)
    Ti, Tj = be.pose_wc(103), be.pose_wc(115)
    n0 = be.stats()["factors"]
    idx = be.add_pose_constraint(103, 115, np.linalg.inv(Ti) @ Tj, (1e-3, 1e-3))
    assert len(idx) == 1 and be.stats()["factors"] == n0 + 1
    assert np.allclose(be.pose_wc(115), Tj, atol=1e-6)  # consistent: nothing moves
    with pytest.raises(ValueError, match="frame 999"):
        be.add_pose_constraint(103, 999, np.eye(4), (0.1, 0.1))
    be.remove_factors(idx)
    assert be.stats()["factors"] == n0


# ---------------------------------------------------------------- reseed after a Sim(3) correction


@pytest.mark.parametrize("compact", [False, True], ids=["slots-kept", "compacted"])
def test_reseed_moves_everything_and_keeps_factors(exact_sim, compact, monkeypatch):
    # a rebuild copies iSAM2's factor list (slots kept) or compacts it: either way the handles stay valid
    import dinovo_slam.backend.isam_backend as isam_backend

    monkeypatch.setattr(isam_backend, "COMPACT_RATIO", 0.0 if compact else 2.0)
    be, idx = make(exact_sim)
    be.refine(5)  # converged, so any later motion would come from the reseed itself
    est, n0 = be.estimate(), be.stats()["factors"]
    s, c, sn = 2.0, np.cos(0.3), np.sin(0.3)
    R = np.array([[c, 0, sn], [0, 1, 0], [-sn, 0, c]])
    t = np.array([1.0, -2.0, 0.5])
    new = {}
    for f, T in est.poses_wc.items():
        N = np.eye(4)
        N[:3, :3], N[:3, 3] = R @ T[:3, :3], s * R @ T[:3, 3] + t
        new[f] = N
    be.reseed(new, {f: s for f in new})
    assert be.stats()["factors"] == n0
    be.refine(2)  # the re-centred gauge/scale priors keep the corrected map where it was put
    after = be.estimate()
    for f in new:
        assert np.allclose(after.poses_wc[f], new[f], atol=1e-5)
    assert np.allclose(after.points_w, s * est.points_w @ R.T + t, atol=1e-6)
    # indices handed out before the reseed still name the same factors
    pid = be.landmark_ids()[0]
    be.remove_factors(be.patch_factors(pid))
    assert pid not in be.landmark_ids()
    with pytest.raises(ValueError, match="frame"):
        be.reseed({12345: np.eye(4)})


@pytest.mark.parametrize("steps", [1, 2])
def test_reseed_takes_as_many_batch_eliminations_as_reseed_steps(exact_sim, steps):
    be, _ = make(exact_sim, reseed_steps=steps)
    be.refine(5)  # converged: the re-seeded map has nowhere else to go
    est = be.estimate()
    shift = np.eye(4)
    shift[:3, 3] = [0.5, 0.0, 0.0]
    be.reseed({f: shift @ T for f, T in est.poses_wc.items()})
    assert sum(r.kind == "reseed" for r in be.records) == steps
    newest = max(est.poses_wc)
    assert np.allclose(be.pose_wc(newest), shift @ est.poses_wc[newest], atol=1e-4)


def _gauss_newton(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, steps: int) -> gtsam.Values:
    for _ in range(steps):
        values = values.retract(graph.linearize(values).optimize())
    return values


def test_reseed_s_batch_steps_are_the_gauss_newton_steps_of_its_graph(exact_sim):
    """The re-seed's steps before iSAM2 is built are plain batch solves: after `reseed_steps` = 3 the map is
    where three Gauss-Newton steps from the re-seeded values put it, and one step (what skipping the batch
    steps would give) is far from there."""
    est = make(exact_sim)[0].estimate()
    frames = sorted(est.poses_wc)
    bent = {}
    for k, f in enumerate(frames):  # a bend the landmarks do not follow: the steps have work to do
        c, s = np.cos(0.01 * k), np.sin(0.01 * k)
        B = np.eye(4)
        B[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
        B[:3, 3] = [0.02 * k, 0.0, 0.0]
        bent[f] = B @ est.poses_wc[f]
    results = {}
    for steps in (1, 3):
        be, _ = make(exact_sim, reseed_steps=steps)
        be.reseed(bent)
        graph, seed = be.factor_graph()
        results[steps] = (be.estimate(), _gauss_newton(graph, seed, steps), _gauss_newton(graph, seed, 1))
    got, want, one_step = results[3]
    gap = max(np.linalg.norm(one_step.atPose3(X(f)).translation() - want.atPose3(X(f)).translation())
              for f in frames)
    assert gap > 1e-4, gap  # one step is not yet there
    for f in frames:
        assert np.allclose(got.poses_wc[f], want.atPose3(X(f)).matrix(), atol=gap * 1e-3)
    ones, want1, _ = results[1]
    for f in frames:
        assert np.allclose(ones.poses_wc[f], want1.atPose3(X(f)).matrix(), atol=gap * 1e-3)


# ---------------------------------------------------------------- degenerate input


def test_patch_seen_once_waits_for_more_edges():
    sim = simulate_handover(6, 10, 5, seed=6)
    be = IsamBackend(BackendConfig(), sim.intrinsics)
    b = sim.batches[0]
    lone = int(b.new_patch_ids[0])
    keep = (b.patch_ids != lone) | (b.target_frame == b.target_frame[b.patch_ids == lone][0])
    held_back = np.nonzero((b.patch_ids == lone) & ~keep)[0]
    assert len(held_back) >= 1
    cut = FactorBatch(b.host[keep], b.patch_ids[keep], b.target_frame[keep], b.target_xy[keep], b.weight[keep],
                      b.new_patch_ids, b.new_patch_host, b.new_patch_xy, b.new_patch_inv_depth, b.new_patch_rgb,
                      b.pose_guesses_wc)
    be.add(cut)
    assert lone not in be.landmark_ids() and be.stats()["patches_pending"] == 1
    assert be.patch_factors(lone) == []
    later = single_edge_batch(lone, int(b.host[0]), int(b.target_frame[held_back[0]]), b.target_xy[held_back[0]])
    assert len(be.add(later)) == 4  # now seen twice: prior + host observation + both edges, in one update
    assert lone in be.landmark_ids() and be.stats()["patches_pending"] == 0
    assert len(be.patch_factors(lone)) == 4


def test_frame_without_guess_is_refused_and_nothing_changes(exact_sim):
    be = IsamBackend(BackendConfig(), exact_sim.intrinsics)
    b = exact_sim.batches[0]
    guesses = dict(b.pose_guesses_wc)
    del guesses[109]
    bad = FactorBatch(b.host, b.patch_ids, b.target_frame, b.target_xy, b.weight, b.new_patch_ids,
                      b.new_patch_host, b.new_patch_xy, b.new_patch_inv_depth, b.new_patch_rgb, guesses)
    with pytest.raises(ValueError, match="109"):
        be.add(bad)
    assert be.frame_ids() == [] and be.stats()["factors"] == 0 and be.stats()["batches"] == 0
    be.add(b)
    assert be.has_frame(109)
    # a frame already in the graph needs no guess; an unknown patch is an error
    pid = be.landmark_ids()[0]
    assert len(be.add(single_edge_batch(pid, 100, 109, (300.0, 200.0)))) == 1
    with pytest.raises(ValueError, match="patch 987654"):
        be.add(single_edge_batch(987654, 100, 103, (300.0, 200.0)))
    with pytest.raises(ValueError, match="hosted by frame"):
        be.add(single_edge_batch(pid, 103, 109, (300.0, 200.0)))


def test_indeterminate_update_is_recovered_and_recorded(monkeypatch):
    # a prior too weak to condition a landmark without parallax makes GTSAM throw for real
    monkeypatch.setattr(F, "LANDMARK_PRIOR_PIXELS", 1e6)
    monkeypatch.setattr(isam_backend, "FAR_DEPTH_RATIO", float("inf"))  # let the far landmark in
    sim = simulate_handover(8, 10, 5, seed=7)
    be = IsamBackend(BackendConfig(), sim.intrinsics)
    for b in sim.batches[:3]:
        be.add(b)
    K, depth, pid = sim.intrinsics, 1e5, 5555
    T1 = be.pose_wc(1)
    pw = T1[:3, :3] @ np.array([(300 - K.cx) / K.fx * depth, (200 - K.cy) / K.fy * depth, depth]) + T1[:3, 3]
    xy = []
    for t in (2, 3):
        T = be.pose_wc(t)
        q = T[:3, :3].T @ (pw - T[:3, 3])
        xy.append([K.fx * q[0] / q[2] + K.cx, K.fy * q[1] / q[2] + K.cy])
    b = sim.batches[3]
    far = FactorBatch(np.r_[b.host, 1, 1], np.r_[b.patch_ids, pid, pid], np.r_[b.target_frame, 2, 3],
                      np.r_[b.target_xy, xy], np.r_[b.weight, np.ones((2, 2))], np.r_[b.new_patch_ids, pid],
                      np.r_[b.new_patch_host, 1], np.r_[b.new_patch_xy, [[300.0, 200.0]]],
                      np.r_[b.new_patch_inv_depth, 1 / depth], np.r_[b.new_patch_rgb, np.zeros((1, 3), np.uint8)],
                      b.pose_guesses_wc)
    n0 = be.stats()["factors"]
    idx = be.add(far)
    st = be.stats()
    assert st["failures"] == 1 and "l5555" in be.failures[0]["reason"]
    assert st["factors_rejected"] == len(be.failures[0]["handles"]) == 4  # prior, host, 2 edges
    assert st["factors"] == n0 + len(idx) - 4  # the rest of the batch went in
    assert pid not in be.landmark_ids() and be.patch_factors(pid) == []
    assert set(int(p) for p in b.new_patch_ids) & set(be.landmark_ids())
    for b in sim.batches[4:]:  # and the backend carries on
        be.add(b)
    assert be.stats()["failures"] == 1 and be.frame_ids() == sim.frame_ids


def test_a_landmark_near_infinity_is_not_inserted():
    # a point 1e5 away (sky, the clamp of the frontend's depth) constrains no translation and made iSAM2 throw
    # (whole batches lost on the city world): it is left out and counted, the rest of the batch goes in
    sim = simulate_handover(8, 10, 5, seed=7)
    be = IsamBackend(BackendConfig(), sim.intrinsics)
    for b in sim.batches[:3]:
        be.add(b)
    K, depth, pid = sim.intrinsics, 1e5, 5555
    b = sim.batches[3]
    far = FactorBatch(np.r_[b.host, 1, 1], np.r_[b.patch_ids, pid, pid], np.r_[b.target_frame, 2, 3],
                      np.r_[b.target_xy, [[300.0, 200.0], [300.0, 200.0]]], np.r_[b.weight, np.ones((2, 2))],
                      np.r_[b.new_patch_ids, pid], np.r_[b.new_patch_host, 1], np.r_[b.new_patch_xy, [[300.0, 200.0]]],
                      np.r_[b.new_patch_inv_depth, 1 / depth], np.r_[b.new_patch_rgb, np.zeros((1, 3), np.uint8)],
                      b.pose_guesses_wc)
    be.add(far)
    st = be.stats()
    assert st["patches_far"] == 1 and st["failures"] == 0
    assert pid not in be.landmark_ids()
    assert set(int(p) for p in b.new_patch_ids) <= set(be.landmark_ids()) | set(be._p_pending)


def test_malformed_batches_are_refused(exact_sim):
    be = IsamBackend(BackendConfig(), exact_sim.intrinsics)
    b = exact_sim.batches[0]
    with pytest.raises(ValueError, match="differ in length"):
        be.add(FactorBatch(b.host[:-1], b.patch_ids, b.target_frame, b.target_xy, b.weight, b.new_patch_ids,
                           b.new_patch_host, b.new_patch_xy, b.new_patch_inv_depth, b.new_patch_rgb,
                           b.pose_guesses_wc))
    guesses = dict(b.pose_guesses_wc)
    guesses[103] = guesses[103] * 2.0
    with pytest.raises(ValueError, match="103"):
        be.add(FactorBatch(b.host, b.patch_ids, b.target_frame, b.target_xy, b.weight, b.new_patch_ids,
                           b.new_patch_host, b.new_patch_xy, b.new_patch_inv_depth, b.new_patch_rgb, guesses))
    be.add(b)
    with pytest.raises(ValueError, match="already known"):
        be.add(b)


def test_backend_imports_no_torch_frontend_or_loop():
    code = ("import sys, dinovo_slam.backend, dinovo_slam.backend.simulate; "
            "bad = [m for m in sys.modules if m == 'torch' or m.startswith(('torch.', 'dinovo_slam.frontend', "
            "'dinovo_slam.loop'))]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_host_edges_invalid_patches_and_timings():
    sim = simulate_handover(6, 10, 5, seed=8)
    b = sim.batches[0]
    host_edge = single_edge_batch(int(b.new_patch_ids[1]), int(b.host[0]), int(b.host[0]), b.new_patch_xy[1])
    inv = b.new_patch_inv_depth.copy()
    inv[0] = -0.5  # behind the camera: not a usable patch
    merged = FactorBatch(np.r_[b.host, host_edge.host], np.r_[b.patch_ids, host_edge.patch_ids],
                         np.r_[b.target_frame, host_edge.target_frame], np.r_[b.target_xy, host_edge.target_xy],
                         np.r_[b.weight, host_edge.weight], b.new_patch_ids, b.new_patch_host, b.new_patch_xy, inv,
                         b.new_patch_rgb, b.pose_guesses_wc)
    be = IsamBackend(BackendConfig(), sim.intrinsics)
    idx = be.add(merged)
    st = be.stats()
    assert st["edges_to_host"] == 1 and st["patches_invalid"] == 1
    assert int(b.new_patch_ids[0]) not in be.landmark_ids()
    n_patches = len(be.landmark_ids())
    n_edges = int(np.isin(b.patch_ids, be.landmark_ids()).sum())  # the host edge is not in b
    assert len(idx) == len(be.frame_ids()) + 2 * n_patches + n_edges  # frame priors, landmark prior + host obs
    rec = be.records[-1]
    assert rec.kind == "batch" and rec.seconds > 0 and rec.new_factors == len(idx) == rec.factors
    assert rec.landmarks == n_patches and rec.frames == len(be.frame_ids())
    assert be.update_times == [rec.seconds] and st["update_ms_max"] == pytest.approx(rec.seconds * 1e3)


def test_checked_poses_are_checked_pose_for_every_frame_and_name_the_bad_one() -> None:
    """The batched pose check of a re-seed (every keyframe of a long map) gives what the one-by-one check
    gives, and its error names the first frame that is not a rigid transform."""
    rng = np.random.default_rng(2)
    poses = {}
    for f in range(0, 60, 3):
        T = np.eye(4)
        T[:3, :3] = gtsam.Rot3.Expmap(rng.normal(size=3)).matrix() + rng.normal(size=(3, 3)) * 1e-9
        T[:3, 3] = rng.normal(size=3)
        poses[f] = T
    got = F.checked_poses(poses, "pose of frame")
    assert list(got) == list(poses)
    for f, T in poses.items():
        np.testing.assert_array_equal(got[f], F.checked_pose(T, "x"))
    bad = dict(poses)
    bad[27] = poses[27] * 1.5
    with pytest.raises(ValueError, match="pose of frame 27: the pose matrix is not a rigid transform"):
        F.checked_poses(bad, "pose of frame")
    bad[27] = np.full((4, 4), np.nan)
    with pytest.raises(ValueError, match="pose of frame 27: expected a finite 4x4"):
        F.checked_poses(bad, "pose of frame")
