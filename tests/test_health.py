"""The health record: the monitor on sample sequences with known answers, the frontend's health sample on
constructed geometry and on the synthetic drive, and the record in metrics.json of clean and degenerate runs.
"""
from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from dinovo_slam.config import load_config
from dinovo_slam.health import HealthMonitor, HealthSample
from dinovo_slam.pipeline import Pipeline

STEADY = HealthSample(keyframe=0, tracked=500, edges=8000, inlier_fraction=0.85, step=0.1, normalised_step=0.03,
                      median_depth=3.3, depth_rescale=1.0, parallax_px=12.0, rotation_deg=1.5, span_frames=3)


def steady(frames: int, seed: int = 0) -> list[HealthSample]:
    """A healthy drive: a few percent of noise on every signal."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(frames):
        n = 1.0 + 0.05 * rng.standard_normal(3)
        out.append(dataclasses.replace(STEADY, keyframe=k, step=STEADY.step * n[0],
                                       normalised_step=STEADY.normalised_step * n[0], parallax_px=12.0 * n[1],
                                       depth_rescale=1.0 + 0.005 * (n[2] - 1.0) / 0.05,
                                       tracked=int(500 * n[2])))
    return out


def feed(samples, reinit_at: int | None = None) -> HealthMonitor:
    mon = HealthMonitor()
    for s in samples:
        mon.add(s.keyframe, s, 1 if reinit_at is not None and s.keyframe >= reinit_at else 0)
    mon.finish()
    return mon


def health_warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "dinovo_slam.health" and r.levelno >= logging.WARNING]


# --- the monitor ---------------------------------------------------------------------------------------
def test_steady_sequence_is_ok(caplog):
    caplog.set_level(logging.INFO)
    mon = feed(steady(100))
    (rec,) = mon.records
    assert rec["status"] == "ok" and rec["warnings"] == []
    assert (rec["segment"], rec["first_frame"], rec["last_frame"], rec["frames"]) == (0, 0, 99, 100)
    assert rec["max_step_change_factor"] < 1.5 and rec["max_depth_rescale_factor"] < 1.1
    assert rec["inlier_fraction_min"] == pytest.approx(0.85) and rec["frames_without_parallax"] == 0
    assert mon.summary() == "health: ok"
    assert health_warnings(caplog) == []
    json.dumps(mon.records)  # JSON-able as it is


def test_step_jumping_threefold_is_one_scale_warning_naming_the_jump(caplog):
    samples = steady(80)
    for s in samples[30:]:  # the map's scale explodes between frames 29 and 30 and stays exploded
        samples[s.keyframe] = dataclasses.replace(s, step=3 * s.step, normalised_step=3 * s.normalised_step)
    mon = feed(samples)
    (rec,) = mon.records
    assert rec["status"] == "degraded"
    (w,) = rec["warnings"]
    assert (w["kind"], w["first_frame"], w["last_frame"]) == ("scale", 29, 30)
    assert 2.5 < w["worst_value"] < 3.6
    (line,) = health_warnings(caplog)  # one line for the stretch, not one per frame
    assert "frames 29-30" in line and "scale" in line
    assert "scale frames 29-30" in mon.summary()


def test_gradual_scale_drift_names_the_whole_drift():
    samples = steady(80)
    for s in samples[40:60]:  # x6 over frames 39-59: x2.2 within every 10 samples of it
        samples[s.keyframe] = dataclasses.replace(s, step=s.step * 6 ** ((s.keyframe - 39) / 20))
    for s in samples[60:]:
        samples[s.keyframe] = dataclasses.replace(s, step=s.step * 6)
    (w,) = feed(samples).records[0]["warnings"]
    assert w["kind"] == "scale" and 38 <= w["first_frame"] <= 42 and 57 <= w["last_frame"] <= 61, w


def test_low_inlier_fraction_for_frames_20_to_30_is_one_warning(caplog):
    samples = [dataclasses.replace(s, inlier_fraction=0.3) if 20 <= s.keyframe <= 30 else s for s in steady(60)]
    rec = feed(samples).records[0]
    assert rec["warnings"] == [{"kind": "low_inliers", "first_frame": 20, "last_frame": 30, "worst_value": 0.3}]
    assert rec["inlier_fraction_min"] == 0.3
    assert len(health_warnings(caplog)) == 1


def test_pure_rotation_stretch_is_a_rotation_warning():
    samples = [dataclasses.replace(s, rotation_deg=9.0, parallax_px=0.2) if 40 <= s.keyframe <= 50 else s
               for s in steady(70)]
    samples[60] = dataclasses.replace(samples[60], rotation_deg=9.0, parallax_px=0.2)  # one frame: no stretch
    rec = feed(samples).records[0]
    assert rec["warnings"] == [{"kind": "rotation_without_parallax", "first_frame": 40, "last_frame": 50,
                                "worst_value": 0.2}]
    assert rec["frames_without_parallax"] == 12


def test_whole_window_depth_rescale_is_flagged():
    samples = [dataclasses.replace(s, depth_rescale=0.85) if 50 <= s.keyframe < 58 else s for s in steady(80)]
    rec = feed(samples).records[0]
    kinds = [w["kind"] for w in rec["warnings"]]
    assert kinds == ["depth_rescale"], rec["warnings"]
    assert rec["max_depth_rescale_factor"] > 2.0


def test_standing_still_is_not_a_scale_change():
    samples = [dataclasses.replace(s, step=1e-5, normalised_step=3e-6, parallax_px=0.01, rotation_deg=0.0)
               if 30 <= s.keyframe < 45 else s for s in steady(70)]
    rec = feed(samples).records[0]
    assert rec["status"] == "ok", rec["warnings"]
    assert rec["frames_without_parallax"] == 15


def test_few_tracked_patches():
    samples = [dataclasses.replace(s, tracked=12) if 10 <= s.keyframe <= 14 else s for s in steady(40)]
    (w,) = feed(samples).records[0]["warnings"]
    assert (w["kind"], w["first_frame"], w["last_frame"], w["worst_value"]) == ("few_tracked", 10, 14, 12)


def test_segments_follow_reinitialisations():
    samples = [dataclasses.replace(s, inlier_fraction=0.3) if 45 <= s.keyframe else s for s in steady(80)]
    mon = HealthMonitor()
    for s in samples:
        reinit = int(s.keyframe >= 50)
        # the new segment needs a few frames to initialise: no sample then
        mon.add(s.keyframe, None if 50 <= s.keyframe < 55 else s, reinit)
    first, second = mon.finish()
    assert (first["segment"], first["first_frame"], first["last_frame"], first["frames"]) == (0, 0, 49, 50)
    assert first["warnings"] == [{"kind": "low_inliers", "first_frame": 45, "last_frame": 49, "worst_value": 0.3}]
    assert (second["segment"], second["first_frame"], second["last_frame"], second["frames"]) == (1, 50, 79, 30)
    assert second["keyframes_judged"] == 25 and second["warnings"][0]["first_frame"] == 55
    assert mon.finish() is mon.records  # finishing again changes nothing


def test_frames_without_a_new_keyframe_are_counted_not_judged():
    mon = HealthMonitor()
    s = steady(1)[0]
    for f in range(5):
        mon.add(f, s)
    (rec,) = mon.finish()
    assert rec["frames"] == 5 and rec["keyframes_judged"] == 1


# --- the frontend's sample on constructed geometry ---------------------------------------------------------
def constructed_window(rotation_deg: float, shift_x: float):
    """Two keyframes: the second moved by `shift_x` along x and turned about y; 50 patches at depth 10 in the
    first, observed in the second (the second hosts 50 more, unobserved)."""
    from dinovo_slam.frontend.geometry_np import inv_pose
    from dinovo_slam.frontend.patch_graph import PatchGraph
    from dinovo_slam.frontend.window_outputs import WindowOutputs

    class Window(WindowOutputs):
        pass

    w = Window()
    w.cfg, w.K, w.initialized = SimpleNamespace(optimization_window=10), np.array([500.0, 500.0, 320.0, 96.0]), True
    g = w.graph = PatchGraph()
    T_wc = np.eye(4)
    T_wc[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(rotation_deg), 0.0]))[0]
    T_wc[0, 3] = shift_x
    g.add_keyframe(0, np.eye(4))
    g.add_keyframe(1, inv_pose(T_wc))
    xy = np.random.default_rng(0).uniform([280, 70], [360, 120], (50, 2))
    ids = g.add_patches(0, xy, np.full(50, 0.1), np.zeros((50, 3), np.uint8))
    g.add_patches(1, xy, np.full(50, 0.1), np.zeros((50, 3), np.uint8))
    weight = np.ones((50, 2))
    weight[:10] = 0.0  # rejected as outliers
    g.add_edges(ids, 1, xy, weight)
    return w


def test_sample_of_a_sideways_step():
    w = constructed_window(0.0, 1.0)
    s = w.health_sample(min_weight=0.05)
    assert s.tracked == 40 and s.edges == 50 and s.inlier_fraction == pytest.approx(0.8)
    assert s.median_depth == pytest.approx(10.0) and s.step == pytest.approx(1.0)
    assert s.normalised_step == pytest.approx(0.1)
    assert s.parallax_px == pytest.approx(500.0 * 1.0 / 10.0)  # fx * baseline / depth
    assert s.rotation_deg == pytest.approx(0.0, abs=1e-9) and s.span_frames == 1
    assert np.isnan(s.depth_rescale)  # nothing to compare with yet
    w.graph.p_invd[:] *= 0.5  # the whole window's depths doubled
    assert w.health_sample(min_weight=0.05).depth_rescale == pytest.approx(2.0)


def test_sample_of_a_pure_rotation():
    s = constructed_window(6.0, 0.0).health_sample(min_weight=0.05)
    assert s.parallax_px == pytest.approx(0.0, abs=1e-6) and s.rotation_deg == pytest.approx(6.0)
    assert s.rotation_deg_per_frame == pytest.approx(6.0) and s.step == pytest.approx(0.0, abs=1e-12)


def test_sample_before_initialisation_is_none():
    w = constructed_window(0.0, 1.0)
    w.initialized = False
    assert w.health_sample(0.05) is None


def test_learned_frontend_reports_image_pixels():
    from dinovo_slam.frontend import build_frontend
    from dinovo_slam.frontend.learned import STRIDE
    from dinovo_slam.types import Intrinsics

    cfg = load_config("default", ["frontend.kind=dinovo", "frontend.learned.weights=random", "frontend.learned.net=tiny"])
    fe = build_frontend(cfg.frontend, Intrinsics(100.0, 100.0, 159.5, 47.5), "cpu", 0)
    assert fe.health_pixel_scale == STRIDE and fe.health_sample(0.05) is None


# --- the classical frontend and the pipeline on a synthetic drive ------------------------------------------
DRIVE_FRAMES = 40  # frames of the synthetic drive (driving_loop, 640x192, ~0.75 m a frame) ...
TURN_FRAMES = 15  # ... then the car stops and turns on the spot, 3 degrees a frame (no parallax)
TURN_DEG = 3.0


@pytest.fixture(scope="module")
def drive_then_turn(tmp_path_factory) -> Path:
    """The first frames of the 150-frame synthetic drive (the conftest's drive150 poses), then a turn on the
    spot. Rendered here (4 s) rather than taken from drive150 (10-20 s to render) to keep this file fast."""
    from dinovo_slam.synth.worlds import build_world
    from dinovo_slam.synth.writer import write_layout

    world = build_world("driving_loop", 150, seed=0)
    poses = list(world.poses_wc[:DRIVE_FRAMES])
    for k in range(1, TURN_FRAMES + 1):
        turn = np.eye(4)
        turn[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(TURN_DEG * k), 0.0]))[0]
        poses.append(poses[DRIVE_FRAMES - 1] @ turn)
    world = dataclasses.replace(world, poses_wc=np.stack(poses), frames=len(poses))
    seq = write_layout(world, tmp_path_factory.mktemp("drive_then_turn"))
    for k in range(world.frames):
        rgb, _ = world.render(k)
        cv2.imwrite(str(seq / "image_2" / f"{k:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return seq


def test_classical_frontend_sample_on_the_synthetic_drive(drive_then_turn):
    from dinovo_slam.data import open_sequence
    from dinovo_slam.frontend import build_frontend

    cfg = load_config("default", [f"data.end={DRIVE_FRAMES}"])
    seq = open_sequence(drive_then_turn, cfg.data)
    fe = build_frontend(cfg.frontend, seq.intrinsics)
    samples = []
    for frame in seq:
        fe.track(frame)
        s = fe.health_sample(cfg.backend.min_weight)
        assert (s is None) == (not fe.initialized)
        if s is not None:
            samples.append(s)
    assert len(samples) > 25
    # measured: inlier fraction 0.80-0.88 (the classical outlier rejection zeroes ~15-20% of the edges),
    # 400-650 patches tracked, parallax 11-24 px over 3 keyframes
    assert np.median([s.inlier_fraction for s in samples]) > 0.75
    assert min(s.inlier_fraction for s in samples) > 0.6
    assert min(s.parallax_px for s in samples) > 2.0 and min(s.tracked for s in samples) > 100
    assert all(abs(s.depth_rescale - 1.0) < 0.1 for s in samples if np.isfinite(s.depth_rescale))


def run(data: Path, out: Path, *overrides: str):
    cfg = load_config("default", ["output.save_plot=false", "output.save_map=false", *overrides])
    return Pipeline(cfg, data, out, show_progress=False).run()


def test_clean_drive_writes_health_ok(drive_then_turn, tmp_path):
    result = run(drive_then_turn, tmp_path, f"data.end={DRIVE_FRAMES}")
    saved = json.loads((result.run_dir / "metrics.json").read_text())
    (rec,) = saved["health"]
    assert rec["status"] == "ok" and rec["warnings"] == [], rec
    assert (rec["segment"], rec["first_frame"], rec["last_frame"], rec["frames"]) == (0, 0, DRIVE_FRAMES - 1,
                                                                                    DRIVE_FRAMES)
    assert rec["keyframes_judged"] > 25 and rec["frames_without_parallax"] == 0
    assert "health: ok" in (result.run_dir / "log.txt").read_text()


def test_turning_on_the_spot_is_flagged_through_the_pipeline(drive_then_turn, tmp_path):
    result = run(drive_then_turn, tmp_path, "backend.process=false")
    (rec,) = result.metrics["health"]
    assert rec["status"] == "degraded"
    rot = [w for w in rec["warnings"] if w["kind"] == "rotation_without_parallax"]
    assert len(rot) == 1, rec["warnings"]
    # the first turning frames still reach driving keyframes within the 3-keyframe parallax span
    assert DRIVE_FRAMES <= rot[0]["first_frame"] <= DRIVE_FRAMES + 5
    # the stretch ends with the turn (the last sample or two may already see the parallax of what follows)
    assert DRIVE_FRAMES + TURN_FRAMES - 3 <= rot[0]["last_frame"] <= DRIVE_FRAMES + TURN_FRAMES - 1
    assert rot[0]["worst_value"] < 0.5
    log_text = (result.run_dir / "log.txt").read_text()
    assert "rotation without parallax" in log_text and "health: degraded" in log_text
    assert json.loads((result.run_dir / "metrics.json").read_text())["health"] == [rec]


def test_interrupted_run_still_writes_its_health(drive_then_turn, tmp_path, monkeypatch):
    from dinovo_slam.frontend.classical import ClassicalFrontend

    real = ClassicalFrontend.track

    def track(self, frame):
        if frame.index == 25:
            raise KeyboardInterrupt
        return real(self, frame)

    monkeypatch.setattr(ClassicalFrontend, "track", track)
    result = run(drive_then_turn, tmp_path, "backend.enabled=false")
    assert result.status == "interrupted"
    (rec,) = json.loads((result.run_dir / "metrics.json").read_text())["health"]
    assert rec["last_frame"] == 24 and rec["frames"] == 25 and rec["status"] == "ok"
