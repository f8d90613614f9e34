"""The learned frontend (DINO-VO / DPVO) end to end with small random networks, and its known-answer parts.

Random networks cannot track (accuracy comes with training): the pipeline tests assert completion, one
finite pose per frame, metrics and factors; the geometry parts (depth prior, keyframe flow, resolution of
the frozen factors, motion probe gating) are checked against constructed answers.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from dinovo_slam.config import DataConfig, FrontendConfig, load_config
from dinovo_slam.errors import WeightsError
from dinovo_slam.data import open_sequence
from dinovo_slam.evaluation import evaluate
from dinovo_slam.frontend import build_frontend
from dinovo_slam.frontend.oracle import install_oracle
from dinovo_slam.frontend.learned import PIXEL_OFFSET, STRIDE, LearnedFrontend
from dinovo_slam.pipeline import Pipeline
from dinovo_slam.trajectory import Trajectory, read_trajectory
from dinovo_slam.types import FactorBatch, Intrinsics

# small enough to run in seconds: few patches, short window, 320x96 images (an 80x24 feature map)
TINY = ["frontend.kind=dinovo", "frontend.learned.weights=random", "frontend.learned.net=tiny", "frontend.patches_per_frame=8",
        "frontend.patch_lifetime=4", "frontend.removal_window=6", "frontend.optimization_window=4",
        "frontend.keyframe_index=2", "frontend.init_frames=4", "frontend.init_iters=2",
        # an untrained update operator's flow says nothing about motion: keep every frame during init
        "frontend.learned.init_min_flow=0", "runtime.device=cpu", "runtime.threads=1", "output.save_plot=false"]
FRAMES = 16  # used by the pipeline tests (of RENDERED frames: 64 frames make the loop with ~1.7 m per frame)
RENDERED = 64
ORACLE_FRAMES = 32
INTR = Intrinsics(100.0, 100.0, 159.5, 47.5)
ORACLE_ATE_FRACTION = 0.02  # stated: with ground-truth flow the frontend alone tracks within 2% of the path


@pytest.fixture(scope="module")
def small_drive(tmp_path_factory) -> Path:
    from dinovo_slam.synth import render_world

    return render_world("driving_loop", tmp_path_factory.mktemp("learned"), frames=RENDERED, seed=0,
                        width=320, height=96)


def run(data: Path, out: Path, *overrides: str):
    cfg = load_config("default", [*TINY, f"data.end={FRAMES}", *overrides])
    return Pipeline(cfg, data, out, show_progress=False).run()


def check_run(result, frames: int) -> dict:
    m = json.loads((result.run_dir / "metrics.json").read_text())
    assert m["status"] == "ok" and m["frames"] == frames
    traj = read_trajectory(result.run_dir / "trajectory_tum.txt")
    assert len(traj) == frames
    assert np.isfinite(traj.poses).all()
    return m


def test_dinovo_random_tiny_tracks_a_synthetic_drive_through_the_pipeline(small_drive, tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="dinovo_slam.frontend"):
        result = run(small_drive, tmp_path)
    assert any("untrained" in r.getMessage() for r in caplog.records)  # never silently
    m = check_run(result, FRAMES)
    assert m["initialized"] and m["frontend"] == "dinovo"
    fs = m["frontend_stats"]
    assert fs["updates"] >= FRAMES - 4  # init iterations + one per frame afterwards
    for stage in ("backbone", "heads", "selector", "correlation", "update", "ba"):
        assert fs[f"{stage}_s"] > 0
    # factors were handed over (an untrained network's factors may well be refused by iSAM2 as degenerate)
    assert fs["frozen_edges"] > 0 and "backend_stats" in m


def test_dpvo_random_in_bfloat16_runs(small_drive, tmp_path):
    """DPVO's encoders (random selection, DPVO's depth rule) with the networks under bfloat16 autocast."""
    result = run(small_drive, tmp_path, "frontend.kind=dpvo", "frontend.learned.dtype=bfloat16", "data.end=10")
    m = check_run(result, 10)
    assert m["initialized"] and m["frontend"] == "dpvo"


def test_frames_without_enough_flow_never_initialise(small_drive, tmp_path):
    """DPVO's motion probe: with an unreachable init_min_flow every frame stays a non-keyframe."""
    result = run(small_drive, tmp_path, "frontend.learned.init_min_flow=1e9", "data.end=6")
    m = check_run(result, 6)
    assert not m["initialized"] and m["keyframes"] == 1


def test_missing_weights_is_an_error_naming_the_options():
    for weights in (None, "none", ""):
        with pytest.raises(WeightsError) as exc:
            build_frontend(FrontendConfig(kind="dinovo", learned={"weights": weights}), INTR)
        msg = str(exc.value)
        assert "--weights" in msg and "frontend.kind=classical" in msg and "random" in msg


def test_the_default_weights_are_the_shipped_network():
    from dinovo_slam.frontend import SHIPPED_CHECKPOINT
    from dinovo_slam.frontend.weights import load_net

    fe = build_frontend(FrontendConfig(kind="dinovo"), INTR)
    shipped = load_net(SHIPPED_CHECKPOINT, "dinovo")
    assert fe.cfg.learned.weights == str(SHIPPED_CHECKPOINT)
    assert fe.net.net_config == shipped.net_config and fe.net.net_config.backbone == "tiny"
    a, b = fe.net.state_dict(), shipped.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # it is a dinovo network: DPVO's kind still needs its own weights, and says so
    with pytest.raises(WeightsError, match="dpvo.pth"):
        build_frontend(FrontendConfig(kind="dpvo"), INTR)


def test_random_networks_are_seeded():
    cfg = FrontendConfig(kind="dinovo", learned={"weights": "random", "net": "tiny"})
    a = build_frontend(cfg, INTR, seed=3).net.state_dict()
    b = build_frontend(cfg, INTR, seed=3).net.state_dict()
    c = build_frontend(cfg, INTR, seed=4).net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


# --- known answers of the geometry around the networks ------------------------------------------------
@pytest.fixture()
def frontend() -> LearnedFrontend:
    return build_frontend(FrontendConfig(kind="dinovo", learned={"weights": "random", "net": "tiny"}), INTR)


def add_frame(fe: LearnedFrontend, fid: int, pose_cw: np.ndarray, invd: np.ndarray, pred: np.ndarray):
    n = invd.size
    fe.graph.add_keyframe(fid, pose_cw)
    xy = np.stack([np.linspace(10, 60, n), np.linspace(5, 20, n)], 1)
    C, D, P = fe.graph.p_gmap.shape[1], fe.graph.p_imap.shape[1], fe.P
    fe.graph.add_learned_patches(fid, xy, invd, np.zeros((n, 3), np.uint8), torch.zeros(n, C, P, P),
                                 torch.zeros(n, D), pred)


def test_depth_prior_rescales_predictions_to_the_window_scale(frontend):
    fe = frontend
    pred_new = np.array([0.5, 1.5])
    assert np.allclose(fe._new_inverse_depths(pred_new), 0.5)  # initialisation: all 0.5
    fe.initialized = True
    add_frame(fe, 0, np.eye(4), np.full(4, 9.0), np.full(4, 1.0))  # outside the last two keyframes
    add_frame(fe, 1, np.eye(4), np.full(4, 2.0), np.full(4, 1.0))
    add_frame(fe, 2, np.eye(4), np.array([1.0, 2.0, 3.0, 2.0]), np.full(4, 1.0))
    # median of the optimised (2) over the mean of the predictions (1): the window is twice the prediction
    assert np.allclose(fe._new_inverse_depths(pred_new), [1.0, 3.0])
    # a patch without a positive prediction, and the w/o-depth ablation: DPVO's median of 3 keyframes (2)
    assert np.allclose(fe._new_inverse_depths(np.array([0.0, 1.5])), [2.0, 3.0])
    fe.cfg = fe.cfg.model_copy(update={"learned": fe.cfg.learned.model_copy(update={"depth_prior": False})})
    assert np.allclose(fe._new_inverse_depths(pred_new), 2.0)


def test_keyframe_flow_of_a_sideways_translation(frontend):
    """Camera moved 0.1 sideways, patches at inverse depth 0.5: every patch moves fx/4 * 0.1 * 0.5."""
    fe = frontend
    add_frame(fe, 0, np.eye(4), np.full(5, 0.5), np.full(5, 1.0))
    moved = np.eye(4)
    moved[0, 3] = -0.1  # T_cw of a camera 0.1 to the right
    fe.graph.add_keyframe(1, moved)
    expected = fe.K[0] * 0.1 * 0.5  # pure translation: full and translation-only flow agree
    assert fe._flow(0, 1) == pytest.approx(expected, rel=1e-9)


def test_frozen_factors_are_in_full_resolution_pixels():
    batch = FactorBatch.empty()
    batch.target_xy = np.array([[0.0, 0.0], [10.0, 2.5]])
    batch.new_patch_xy = np.array([[3.0, 4.0]])
    out = LearnedFrontend._full_resolution(batch)
    assert np.allclose(out.target_xy, [[PIXEL_OFFSET, PIXEL_OFFSET], [10 * STRIDE + 1.5, 2.5 * STRIDE + 1.5]])
    assert np.allclose(out.new_patch_xy, [[3 * STRIDE + 1.5, 4 * STRIDE + 1.5]])
    # the quarter-resolution intrinsics follow the same pixel-centre convention
    fe = build_frontend(FrontendConfig(kind="dinovo", learned={"weights": "random", "net": "tiny"}), INTR)
    x_full = 123.0
    u = (x_full - PIXEL_OFFSET) / STRIDE
    assert (u - fe.K[2]) / fe.K[0] == pytest.approx((x_full - INTR.cx) / INTR.fx)


def test_learned_graph_keeps_features_and_hidden_states_aligned_through_deletions():
    from dinovo_slam.frontend.learned_graph import LearnedPatchGraph

    g = LearnedPatchGraph(match_dim=2, context_dim=3, patch_size=1, device=torch.device("cpu"))
    for f in range(3):
        g.add_keyframe(f, np.eye(4))
        ids = g.add_learned_patches(f, np.zeros((2, 2)), np.ones(2), np.zeros((2, 3), np.uint8),
                                    torch.full((2, 2, 1, 1), float(f)), torch.full((2, 3), float(f)),
                                    np.full(2, float(f)))
        for t in range(3):
            g.add_edges(ids, t, np.zeros((2, 2)), np.zeros((2, 2)))
    # tag each edge's hidden state with (host, target) so that alignment can be checked after deletions
    g.e_net = torch.stack([torch.as_tensor([float(g.p_host[g.rows(np.array([p]))[0]]), float(t), 0.0])
                           for p, t in zip(g.e_patch, g.e_frame)])
    g.remove_keyframe(1)  # its patches and every edge into it
    batch = g.freeze_hosts([0])
    assert batch.num_edges == 4  # frame 0's two patches into frames 0 and 2
    assert g.p_host.tolist() == [2, 2]
    assert (g.p_gmap == 2.0).all() and (g.p_imap == 2.0).all() and (g.p_pred == 2.0).all()
    assert g.e_net.shape[0] == g.e_patch.size == 4
    assert g.e_net[:, 0].tolist() == [2.0] * 4 and g.e_net[:, 1].tolist() == g.e_frame.astype(float).tolist()


def test_with_ground_truth_flow_the_frontend_recovers_the_trajectory(small_drive):
    """A perfect update operator: what remains is the frontend's own geometry (reprojection of the 1/4
    resolution patches, motion probe, window BA, keyframe removal, non-keyframe poses)."""
    cfg = load_config("default", [*TINY, "frontend.learned.init_min_flow=2"])
    seq = open_sequence(small_drive, DataConfig(end=ORACLE_FRAMES))
    frames = {f.index: f for f in seq.frames()}
    fe = build_frontend(cfg.frontend, seq.intrinsics, "cpu", 0)
    install_oracle(fe, frames, skip_correlation=False)
    for k in sorted(frames):
        fe.track(frames[k])
    fe.finish()
    traj = fe.trajectory_wc()
    ids = sorted(traj)
    assert ids == sorted(frames) and fe.initialized
    m = evaluate(Trajectory(np.array(ids, float), np.stack([traj[i] for i in ids])),
                 Trajectory(np.array(ids, float), np.stack([frames[i].pose_wc for i in ids])))
    assert m.ate_rmse_m < ORACLE_ATE_FRACTION * m.path_length_m, (m.ate_rmse_m, m.path_length_m)


def test_the_learned_flow_estimator_measures_points_with_the_update_operator(small_drive):
    """Proximity parity: the learned frontend offers a flow estimator (the update operator on edges between
    two arbitrary images). Its outputs are the protocol's: one finite position and weight in (0, 1) per point,
    deterministic, and the object survives the trip to the map worker process (pickle)."""
    import pickle

    from dinovo_slam.frontend.learned_flow import LearnedFlowEstimator

    cfg = load_config("default", TINY)
    seq = open_sequence(small_drive, DataConfig())
    fe = build_frontend(cfg.frontend, seq.intrinsics, device="cpu", seed=0)
    est = fe.flow_estimator()
    assert isinstance(est, LearnedFlowEstimator)
    a, b = seq[0].image, seq[1].image
    pts = np.array([[40.0, 30.0], [100.5, 50.25], [250.0, 70.0]])
    xy, w = est(a, b, pts, pts + 1.0)
    assert xy.shape == (3, 2) and w.shape == (3, 2)
    assert np.isfinite(xy).all() and ((w > 0) & (w < 1)).all()
    xy2, w2 = pickle.loads(pickle.dumps(est))(a, b, pts, pts + 1.0)
    assert np.allclose(xy, xy2) and np.allclose(w, w2)
    gray = a.mean(axis=2).astype(np.uint8)
    assert np.isfinite(est(gray, gray, pts, pts)[0]).all()  # the map worker sends grey images
    with pytest.raises(ValueError, match="guesses"):
        est(a, b, pts, pts[:2])
