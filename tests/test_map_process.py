"""The map worker process (backend + loop module off the frontend's thread, dinovo_slam/map_process.py).

Known answers: the same run inline and in the worker gives the same trajectory (the frontend never sees the
backend without loop closure); a loop correction reaches the frontend exactly `process_lag_frames` frames
after the batch that produced it; the worker's log records reach the run's log.txt; a worker that cannot
start or dies is reported, and the run still writes the frontend's trajectory.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from dinovo_slam.config import load_config
from dinovo_slam.map_process import MapProcess, MapWorkerError
from dinovo_slam.pipeline import Pipeline
from dinovo_slam.trajectory import read_trajectory

REVISIT = 70  # frames of the loop's start driven again after its end (the drive ends where it began)
SAME_PLACE_M = 15.0


def run(data: Path, out: Path, preset: str, *sets: str):
    cfg = load_config(preset, ["output.save_plot=false", "runtime.threads=1", *sets])
    return Pipeline(cfg, data, out, show_progress=False).run()


@pytest.fixture(scope="module")
def drive_and_revisit(drive150: Path, tmp_path_factory) -> Path:
    """The 150-frame loop followed by its first REVISIT frames again: a continuous drive (frame 149 is
    next to frame 0) that revisits the start early enough for a correction to reach the frontend."""
    from dinovo_slam.synth.revisit import revisit_sequence

    return revisit_sequence(drive150, REVISIT, tmp_path_factory.mktemp("revisit"))


def test_inline_and_worker_process_give_the_same_trajectory(drive150: Path, tmp_path: Path, default_run150) -> None:
    inline = run(drive150, tmp_path / "inline", "default", "backend.process=false")
    worker = default_run150  # the same settings with backend.process=true (conftest.py)
    assert worker.metrics["map_worker"]["mode"] == "process"
    assert inline.metrics["map_worker"]["mode"] == "inline"
    a = read_trajectory(inline.run_dir / "trajectory_tum.txt")
    b = read_trajectory(worker.run_dir / "trajectory_tum.txt")
    assert len(a) == len(b) == 150
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-9)  # the backend's keyframe poses, both ways
    assert worker.metrics["ate_rmse_m"] == pytest.approx(inline.metrics["ate_rmse_m"], abs=1e-9)
    assert worker.metrics["map_worker"]["peak_rss_mb"] > 0


def test_lag_zero_never_waits_for_the_worker(drive150: Path, tmp_path: Path) -> None:
    res = run(drive150, tmp_path / "live", "default", "backend.process_lag_frames=0", "data.end=60")
    mw = res.metrics["map_worker"]
    assert mw["lag_frames"] == 0 and mw["waits"] == 0 and mw["wait_s_total"] == 0.0, mw
    assert res.metrics["status"] == "ok" and res.metrics["ate_percent_of_path"] < 1.0
    # the timelines of both processes (benchmarks/long_run.py reads them)
    frames = np.genfromtxt(res.run_dir / "timeline.csv", delimiter=",", names=True)
    assert frames.size == 60 and (frames["rss_mb"] > 0).all() and (np.diff(frames["wall_s"]) >= 0).all()
    assert (frames["map_wait_s"] == 0).all()  # lag 0: the frontend never waited (message pumping is not a wait)
    batches = np.genfromtxt(res.run_dir / "map_timeline.csv", delimiter=",", names=True)
    assert batches.size >= 30 and (batches["rss_mb"] > 0).all() and (batches["factors"] > 0).all()


LAG = 20  # frames between a batch and the correction it produced reaching the frontend


@pytest.fixture(scope="module")
def loop_run(drive_and_revisit: Path, tmp_path_factory):
    """kitti_loop in the worker with a lag of LAG frames: one run for the lag test and the error ratio."""
    return run(drive_and_revisit, tmp_path_factory.mktemp("loop"), "kitti_loop", f"backend.process_lag_frames={LAG}")


@pytest.mark.slow
def test_loop_correction_reaches_the_frontend_after_the_stated_lag(drive_and_revisit: Path, loop_run) -> None:
    res, lag = loop_run, LAG
    m = res.metrics
    gt = np.loadtxt(drive_and_revisit.parents[1] / "poses" / "00.txt").reshape(-1, 3, 4)
    classical = [l for l in m["loop_closures"] if l["source"] == "classical" and not l["removed"]]
    assert classical, m["loop_stats"]
    for l in m["loop_closures"]:  # true revisits only
        assert np.linalg.norm(gt[l["frame_i"]][:, 3] - gt[l["frame_j"]][:, 3]) < SAME_PLACE_M, l
    applied = [c for c in m["map_worker"]["corrections"] if c["applied_at"] is not None]
    assert applied, m["map_worker"]  # at least one correction reached the frontend before the end
    for c in applied:
        assert c["applied_at"] == c["submitted_at"] + lag, c  # exactly: the run does not depend on timing
    assert m["map_worker"]["corrections_applied"] == len(m["map_worker"]["corrections"])
    assert "loop closed" in (res.run_dir / "log.txt").read_text()  # the worker's log reaches log.txt
    assert m["status"] == "ok"


@pytest.fixture(scope="module")
def no_loop_run(drive_and_revisit: Path, tmp_path_factory) -> dict:
    """The baseline of the loop tests: the same run without loop closure (kitti_loop's final refinement
    too, so that a ratio is the loops' alone). Measured 0.276 m (0.790 m with the 21 px LK window)."""
    return run(drive_and_revisit, tmp_path_factory.mktemp("base"), "kitti", "backend.final_refine=2").metrics


@pytest.mark.slow
def test_loops_halve_the_error_of_the_run_without_them(loop_run, no_loop_run: dict) -> None:
    """Not a fixed percentage: the drive without loops already scores 0.17 %, under the 1 % this test used
    to ask. Measured: 0.053 m against 0.276 m (0.19; 0.055 m before loops were measured by PnP); with the 21 px LK window 0.203 m against 0.790 m,
    and 0.461 m without the final refinement (its last correction was still pending at the end)."""
    loop = loop_run.metrics
    assert loop["ate_rmse_m"] <= 0.5 * no_loop_run["ate_rmse_m"], (loop["ate_rmse_m"], no_loop_run["ate_rmse_m"])


@pytest.mark.slow
def test_loops_still_close_on_frozen_landmarks(drive_and_revisit: Path, tmp_path: Path, no_loop_run: dict) -> None:
    """With a small active region (backend.active_keyframes) the revisited start is retired when the drive
    comes back to it: the classical loop and the proximity pairs must still close on the frozen map
    (proximity pairs to retired frames join the Sim(3) pose graph, which re-solves the retired map from the
    relative poses it had when it retired, kept loops converted to the rescaled map's units) and halve the
    error of the run without loops. Measured 0.085 m against 0.276 m (0.31), with classical loops measured
    by PnP (`loop.pnp_refine`). Before that, with the 11 px Lucas-Kanade window, it failed: 0.851 m, the
    weak loop 0-137 (33 inliers) measured a Sim(3) scale of 1.117 by the 3-D-3-D fit (1.017 by the depth
    ratio after PnP) and, once the start was retired, bent the retired map to it."""
    res = run(drive_and_revisit, tmp_path / "frozen", "kitti_loop", f"backend.process_lag_frames={LAG}",
              "backend.active_keyframes=40", "backend.landmark_prior_px=200",
              "backend.freeze_every=10")  # the schedule the figures above were measured with (default now 50)
    m = res.metrics
    assert m["backend_stats"]["frozen_landmarks"] > 0.5 * m["backend_stats"]["landmarks"], m["backend_stats"]
    assert any(l["source"] == "classical" and not l["removed"] for l in m["loop_closures"]), m["loop_stats"]
    gt = np.loadtxt(drive_and_revisit.parents[1] / "poses" / "00.txt").reshape(-1, 3, 4)
    for l in m["loop_closures"]:  # true revisits only, classical and proximity
        assert np.linalg.norm(gt[l["frame_i"]][:, 3] - gt[l["frame_j"]][:, 3]) < SAME_PLACE_M, l
    assert m["ate_rmse_m"] <= 0.5 * no_loop_run["ate_rmse_m"], (m["ate_rmse_m"], no_loop_run["ate_rmse_m"])
    retired = [l for l in m["loop_closures"] if l["source"] == "proximity" and l["frame_j"] - l["frame_i"] > 100]
    assert retired, m["loop_closures"]  # the revisit's proximity pairs reach the retired start


def test_a_worker_that_cannot_start_is_reported_before_the_run_folder(drive150: Path, tmp_path: Path) -> None:
    cfg = load_config("kitti_loop", ["loop.vocabulary=" + str(tmp_path / "missing.npz")])
    with pytest.raises(Exception, match="missing.npz"):
        Pipeline(cfg, drive150, tmp_path / "out", show_progress=False).run()
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_a_dead_worker_is_reported_not_waited_for() -> None:
    from dinovo_slam.types import Intrinsics

    cfg = load_config("default", [])
    m = MapProcess(cfg, Intrinsics(500.0, 500.0, 320.0, 96.0))
    try:
        m._proc.kill()
        m._proc.join(timeout=10)
        with pytest.raises(MapWorkerError, match="died"):
            m.keyframe_poses()
    finally:
        m.close()


def _pose(x: float, yaw_deg: float = 0.0) -> np.ndarray:
    a = np.radians(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[0, 3] = x
    return T


def test_a_correction_moves_known_frames_to_their_corrected_pose_and_others_with_their_anchor() -> None:
    from dinovo_slam.mapping import Correction, moved_batch
    from dinovo_slam.types import FactorBatch

    before = {0: _pose(0.0), 5: _pose(5.0)}
    after = {0: _pose(0.0), 5: _pose(4.0, 10.0)}  # the loop pulled frame 5 back 1 m and turned it
    c = Correction(0, before, after, 1)
    window = {5: _pose(5.2), 7: _pose(7.2)}  # the frontend's own estimate differs from the backend's
    moved = c.move(window)
    np.testing.assert_allclose(moved[5], after[5])
    # frame 7 keeps its pose relative to frame 5 as the window had it
    np.testing.assert_allclose(np.linalg.inv(moved[5]) @ moved[7], np.linalg.inv(window[5]) @ window[7], atol=1e-12)
    alone = c.move({7: _pose(7.2)})  # without frame 5 in the set: relative to the backend's frame 5
    np.testing.assert_allclose(np.linalg.inv(after[5]) @ alone[7], np.linalg.inv(before[5]) @ _pose(7.2), atol=1e-12)
    batch = dataclasses.replace(FactorBatch.empty(), pose_guesses_wc={5: _pose(5.1), 9: _pose(9.0)})
    guesses = moved_batch(batch, c).pose_guesses_wc
    np.testing.assert_allclose(guesses[5], after[5])
    np.testing.assert_allclose(np.linalg.inv(guesses[5]) @ guesses[9], np.linalg.inv(_pose(5.1)) @ _pose(9.0),
                               atol=1e-12)


def test_a_worker_dying_mid_run_fails_the_run_but_keeps_the_frontend_trajectory(drive150: Path, tmp_path: Path,
                                                                                monkeypatch) -> None:
    real = MapProcess.submit
    calls = []

    def submit_then_die(self, batch, frame, count):
        real(self, batch, frame, count)
        calls.append(frame)
        if len(calls) == 5:
            self._proc.kill()

    monkeypatch.setattr(MapProcess, "submit", submit_then_die)
    cfg = load_config("default", ["output.save_plot=false", "runtime.threads=1", "data.end=60"])
    with pytest.raises(RuntimeError, match="map worker process died"):
        Pipeline(cfg, drive150, tmp_path / "out", show_progress=False).run()
    run_dir = (tmp_path / "out" / "latest").resolve()
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["status"] == "failed" and "MapWorkerError" in m["error"]
    traj = read_trajectory(run_dir / "trajectory_tum.txt")
    assert len(traj) == m["frames"] > calls[4]  # every frame tracked so far, from the frontend's own poses
    assert "map_error" in m
