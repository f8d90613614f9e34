"""The SLAM pipeline: reader -> frontend -> map (backend + loop module) -> outputs. `run()` is a list of steps.

The map (dinovo_slam/mapping.py) runs in a worker process by default (`backend.process`): the frontend hands
it each frozen batch and goes on; a loop correction comes back `backend.process_lag_frames` frames later
and moves the frontend window then.

Whatever happens (Ctrl-C, an error in the middle), the run folder receives the trajectory so far, the
effective config, the metrics and the log.
"""
from __future__ import annotations

import logging
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import Config, save_config
from .errors import TrajectoryError
from .mapping import MapHandle, current_rss_mb, peak_rss_mb
from .data import open_sequence
from .progress import track
from .run_folder import attach_log_file, create_run_folder, write_csv, write_json
from .threads import limit_threads
from .trajectory import Trajectory, write_kitti, write_tum
from .types import FactorBatch, Frame, FrontendStatus

log = logging.getLogger("dinovo_slam.pipeline")


TIMELINE_COLUMNS = ("frame", "wall_s", "track_s", "map_wait_s", "rss_mb")  # timeline.csv, one row per frame


def resolve_device(name: str) -> str:
    """`auto` becomes cuda when a GPU is usable, else cpu (torch imported here, never at package import)."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("runtime.device=cuda but no CUDA device is available (use runtime.device=cpu)")
    return name


def seed_everything(seed: int, threads: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    limit_threads(threads)  # torch, OpenCV and numpy's BLAS


def frontend_threads(cfg: Config) -> int:
    """`runtime.threads`; its default (0, all cores) leaves one core to the map worker process: on 2 cores
    the frontend's threads and the worker otherwise contend (measured: 5.7 fps against 8.9 fps)."""
    if cfg.runtime.threads > 0 or not (cfg.backend.enabled and cfg.backend.process):
        return cfg.runtime.threads
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores - 1)


@dataclass
class RunResult:
    run_dir: Path
    metrics: dict[str, Any]
    trajectory: Trajectory | None
    status: str = "ok"  # ok | interrupted | failed
    error: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


class Pipeline:
    def __init__(self, cfg: Config, data: str | Path, out: str | Path | None = None,
                 show_progress: bool | None = None) -> None:
        self.cfg = cfg
        self.data = Path(data)
        self.out = out
        self.show_progress = show_progress

    # ----------------------------------------------------------------------------------------------
    def run(self) -> RunResult:
        cfg = self.cfg
        self.sequence = open_sequence(self.data, cfg.data)
        seed_everything(cfg.runtime.seed, frontend_threads(cfg))
        self.device = resolve_device(cfg.runtime.device)
        # built before the run folder: missing weights or a bad device leave no empty run behind
        self.frontend = self._build_frontend()
        self.viewer = self._build_viewer()
        self.map = self._open_map()
        limit_threads(frontend_threads(cfg))  # again: libraries the frontend and the map loaded since
        self.run_dir = create_run_folder(self.out or cfg.output.dir or Path("runs") / self.sequence.name)
        self._log_handler = attach_log_file(self.run_dir)
        logging.getLogger("evo").setLevel(logging.WARNING)
        save_config(cfg, self.run_dir / "config.yaml")
        log.info("run folder %s; reading %s", self.run_dir, self.data)
        self.timestamps: dict[int, float] = {}
        self.gt: dict[int, np.ndarray] = {}
        self.skipped: list[int] = []
        self.count = 0  # frames tracked so far: the clock of the map worker's lag
        self.timeline: list[tuple] = []  # per frame: index, wall s, track s, wait for the map s, RSS MiB
        self._start_map_record()
        self._start_health()
        self.status, self.error = "ok", None
        self.t_start = time.perf_counter()
        try:
            self._process_frames()
            self._hand_over(self.frontend.finish())
            self._apply_corrections(self.map.drain())
            self._finish_map()
        except KeyboardInterrupt:
            self.status = "interrupted"
            log.warning("interrupted: writing what was computed so far")
        except Exception as exc:  # noqa: BLE001 - written to the run folder, then re-raised
            self.status, self.error = "failed", f"{type(exc).__name__}: {exc}"
            log.exception("run failed; writing what was computed so far")
        finally:
            result = self._write_outputs()
            self._close()
        if self.status == "failed":
            raise RuntimeError(f"run failed ({self.error}); partial results in {self.run_dir}")
        return result

    # --- steps ---------------------------------------------------------------------------------------
    def _build_frontend(self):
        from .frontend import build_frontend

        return build_frontend(self.cfg.frontend, self.sequence.intrinsics, self.device, self.cfg.runtime.seed)

    def _open_map(self) -> MapHandle:
        from .mapping import open_map

        return open_map(self.cfg, self.sequence.intrinsics, self.frontend.flow_estimator())

    def _apply_corrections(self, corrections) -> None:
        """Move the frontend window by the map's loop corrections that are due."""
        from .mapping import move_window

        for c in corrections:
            move_window(self.frontend, c)

    def _report_loops(self, metrics: dict[str, Any]) -> None:
        if self.map.loop_enabled:
            metrics["loop_closures"] = self.map.loop_summary(metrics.get("sim3_scale"))
            metrics["loop_stats"] = self.map.loop_stats()

    def _process_frames(self) -> None:
        try:
            total: int | None = len(self.sequence)
        except TypeError:  # a live camera has no length
            total = None
        for frame in track(self.sequence.frames(self._skip_unreadable), total, "tracking", self.show_progress):
            self._process(frame)

    def _skip_unreadable(self, index: int, exc: Exception) -> None:
        log.warning("skipping frame %d: %s", index, exc)
        self.skipped.append(index)

    def _process(self, frame: Frame) -> None:
        self.timestamps[frame.index] = frame.timestamp
        if frame.pose_wc is not None:
            self.gt[frame.index] = frame.pose_wc
        self.current_frame = frame.index
        self.image_size = self.image_size or (frame.image.shape[1], frame.image.shape[0])
        if self.map.loop_enabled:
            from .loop.vocabulary import to_gray

            self.map.observe_frame(frame.index, to_gray(frame.image))
        t0 = time.perf_counter()
        batch = self.frontend.track(frame)
        t_track = time.perf_counter() - t0
        self.count += 1
        self._check_frontend_finite(frame.index, batch)
        self._sample_health(frame.index)
        self.viewer.on_frame(frame, self.frontend, self.map if self.cfg.backend.enabled else None)
        self._hand_over(batch)
        self._apply_corrections(self.map.due(self.count))
        t_wait = self.map.take_blocked_s()
        self._follow_reinitialisation()
        self.timeline.append((frame.index, round(time.perf_counter() - self.t_start, 4), round(t_track, 5),
                              round(t_wait, 5), round(current_rss_mb(), 1)))

    def _hand_over(self, batch: FactorBatch) -> None:
        if not self.cfg.backend.enabled or batch.num_edges == 0:
            return
        self.map.submit(batch, self.current_frame, self.count)

    def _finish_map(self) -> None:
        if self.cfg.backend.enabled and self.cfg.backend.final_refine > 0:
            seconds = self.map.finish()
            log.info("final refinement of the map: %d Gauss-Newton iterations, %.1f s",
                     self.cfg.backend.final_refine, seconds)

    # --- outputs -------------------------------------------------------------------------------------
    def _final_keyframe_poses(self) -> dict[int, np.ndarray] | None:
        if not self.cfg.backend.enabled:
            return None
        try:
            return self.map.keyframe_poses()
        except Exception as exc:  # noqa: BLE001 - fall back to the frontend's own estimate
            log.error("backend estimate unavailable (%s); using the frontend's poses", exc)
            return None

    def _trajectory(self) -> Trajectory | None:
        poses = self.frontend.trajectory_wc(self._final_keyframe_poses())
        if not poses:
            return None
        ids = sorted(poses)
        return Trajectory(np.array([self.timestamps[i] for i in ids]), np.stack([poses[i] for i in ids]))

    def _write_outputs(self) -> RunResult:
        wall = time.perf_counter() - self.t_start
        metrics: dict[str, Any] = {"status": self.status, "frames": len(self.timestamps), "wall_s": wall,
                                   "fps": len(self.timestamps) / wall if wall > 0 else 0.0,
                                   "peak_rss_mb": peak_rss_mb(), "device": self.device,
                                   "frontend": self.cfg.frontend.kind}
        if self.error:
            metrics["error"] = self.error
        if self.skipped:
            metrics["skipped_frames"] = self.skipped
        metrics["health"] = self._health_records()
        traj = None
        try:
            traj = self._trajectory()
            status = self.frontend.status()
            metrics["initialized"] = status.initialized
            metrics["keyframes"] = len(self.frontend.keyframe_poses_wc())
            metrics["frontend_stats"] = self.frontend.stats()
            metrics["tracking_lost"] = self._tracking_lost(status)
            if self.cfg.backend.enabled:
                self._map_stats(metrics)
            if not metrics["initialized"]:
                log.warning("the frontend could not initialise (too little motion or texture): "
                            "every frame keeps the first pose")
            if traj is not None:
                write_tum(self.run_dir / "trajectory_tum.txt", traj)
                write_kitti(self.run_dir / "trajectory_kitti.txt", traj)
                metrics.update(self._evaluate(traj))
            self._report_loops(metrics)
            if self.cfg.output.save_map:
                self._write_map()
                self._map_accuracy(metrics)
        except Exception as exc:  # noqa: BLE001 - metrics.json must still be written
            log.exception("writing outputs failed")
            metrics["output_error"] = f"{type(exc).__name__}: {exc}"
        write_csv(self.run_dir / "timeline.csv", [dict(zip(TIMELINE_COLUMNS, r)) for r in self.timeline])
        write_json(self.run_dir / "metrics.json", metrics)
        return RunResult(self.run_dir, metrics, traj, self.status, self.error)

    def _map_stats(self, metrics: dict[str, Any]) -> None:
        """The map's statistics; a map worker that died costs these, not the trajectory written after them."""
        metrics["map_worker"] = self.map.stats()
        try:
            write_csv(self.run_dir / "map_timeline.csv", self.map.timeline_rows())
            metrics["backend_stats"] = self.map.backend_stats()
            worker_rss = self.map.worker_peak_rss_mb()
            if worker_rss is not None:
                metrics["map_worker"]["peak_rss_mb"] = worker_rss
        except Exception as exc:  # noqa: BLE001
            log.error("map statistics unavailable: %s", exc)
            metrics["map_error"] = f"{type(exc).__name__}: {exc}"

    def _evaluate(self, traj: Trajectory) -> dict[str, Any]:
        ids = [i for i in sorted(self.timestamps) if i in self.gt]
        if len(ids) < 3:
            return {}
        from .evaluation import evaluate
        from .plotting import plot_trajectories

        gt = Trajectory(np.array([self.timestamps[i] for i in ids]), np.stack([self.gt[i] for i in ids]))
        try:
            m = evaluate(traj, gt)
        except TrajectoryError as exc:  # e.g. a trajectory that never moved: no Sim(3) alignment exists
            log.warning("no Sim(3) ATE: %s", exc)
            out = {"ate_rmse_m": None, "ate_error": str(exc), "gt_poses": len(ids)}
            try:  # a rigid alignment still says how far the (static) estimate is from the ground truth
                out["ate_se3_rmse_m"] = evaluate(traj, gt, align="se3").ate_rmse_m
            except TrajectoryError:
                pass
            return out
        out = {"ate_rmse_m": m.ate_rmse_m, "path_length_m": m.path_length_m,
               "ate_percent_of_path": m.ate_percent_of_path, "rpe_trans_rmse_m": m.rpe_trans_rmse_m,
               "rpe_rot_rmse_deg": m.rpe_rot_rmse_deg, "sim3_scale": m.scale, "gt_poses": len(ids),
               "loop_closures": []}
        log.info("ATE RMSE (Sim(3)): %.4f m over %.1f m of path", m.ate_rmse_m, m.path_length_m)
        if self.cfg.output.save_plot:
            plot_trajectories(self.run_dir / "trajectory.png", gt, traj, title=self.sequence.name, metrics=m)
        return out

    def _write_map(self) -> None:
        if not self.cfg.backend.enabled:
            return
        from .map_io import MAP_FILE, build_map, save_map, write_ply

        est = self.map.full_estimate()
        if est is None or est.points_w.shape[0] == 0:
            return

        write_ply(self.run_dir / "map.ply", est.points_w, est.point_rgb)
        if self.image_size is not None:  # map.npz: what `dinovo export` builds its files from
            save_map(self.run_dir / MAP_FILE, build_map(est, self.sequence.intrinsics, self.image_size,
                                                        self.map.observation_arrays()))

    def _map_accuracy(self, metrics: dict[str, Any]) -> None:
        """On a synthetic world, the map against its exact geometry (dinovo_slam/map_accuracy.py); a step
        that fails costs this figure only (a warning), never the run."""
        from .map_accuracy import find_world_dir, run_and_record

        world = find_world_dir(self.data)
        if (not self.cfg.output.map_accuracy or world is None or self.status != "ok"
                or not (self.run_dir / "map.npz").is_file()):
            return
        try:
            acc = run_and_record(self.run_dir, world, write=False, plot=self.cfg.output.save_plot)
        except KeyboardInterrupt:  # the run itself is complete: its files are still written
            log.warning("interrupted: map accuracy skipped")
            self.status = metrics["status"] = "interrupted"
            return
        except Exception as exc:  # noqa: BLE001 - a diagnostic
            log.warning("map accuracy against %s not computed: %s: %s", world, type(exc).__name__, exc)
            return
        metrics["map_accuracy"] = f = acc.figures
        if f["points"]:
            log.info("map accuracy: %d points, median %.3f m, p90 %.3f m, %.0f%% within 0.5 m of the surface",
                     f["points"], f["median_m"], f["p90_m"], 100.0 * f["fraction_within_m"]["0.5"])

    # --- health record: degenerate stretches named without ground truth (dinovo_slam/health.py) -------
    def _start_health(self) -> None:
        from .health import HealthMonitor

        self.health = HealthMonitor(min_tracked=max(1, self.cfg.frontend.patches_per_frame // 2))
        self._health_broken = False

    def _sample_health(self, index: int) -> None:
        """One sample per tracked frame; a failing sample costs the health record, never the run."""
        if self._health_broken:
            return
        try:
            sample = self.frontend.health_sample(self.cfg.backend.min_weight)
            self.health.add(index, sample, self.frontend.status().reinitialisations)
        except Exception:  # noqa: BLE001 - a diagnostic must not stop tracking
            log.exception("frame %d: health sample failed; no further health samples this run", index)
            self._health_broken = True

    def _health_records(self) -> list[dict[str, Any]]:
        """Per-segment health records for metrics.json, and the end-of-run line ("health: ok" or the
        degraded stretches)."""
        try:
            records = self.health.finish()
            line = self.health.summary()
        except Exception as exc:  # noqa: BLE001 - metrics.json must still be written
            log.exception("health record failed")
            return [{"error": f"{type(exc).__name__}: {exc}"}]
        (log.info if all(r["status"] == "ok" for r in records) else log.warning)(line)
        return records

    # --- map record, finiteness guards, live view, tracking loss (tools around the core) -------------
    def _start_map_record(self) -> None:
        self._reinitialisations = 0
        self.image_size: tuple[int, int] | None = None
        self.current_frame: int | None = None

    def _build_viewer(self):
        from .viewer import build_viewer

        return build_viewer(self.cfg.output.viewer, save=self.cfg.output.viewer_save)

    def _check_frontend_finite(self, index: int, batch: FactorBatch) -> None:
        """NaN/inf out of the frontend stops the run here, naming the frame (not later, in the backend)."""
        from .errors import EstimateError

        for f, T in self.frontend.window_poses_wc().items():
            if not np.isfinite(T).all():
                raise EstimateError(f"frame {index}: the frontend's pose of keyframe {f} is not finite")
        for name in ("target_xy", "weight", "new_patch_xy", "new_patch_inv_depth"):
            if not np.isfinite(getattr(batch, name)).all():
                raise EstimateError(f"frame {index}: the frontend's {name.replace('_', ' ')} is not finite")
        for f, T in batch.pose_guesses_wc.items():
            if not np.isfinite(T).all():
                raise EstimateError(f"frame {index}: the frontend's pose guess of keyframe {f} is not finite")

    def _follow_reinitialisation(self) -> None:
        """After the frontend re-initialised (tracking lost), the new map shares no observation with the
        old one: the map service starts a new backend segment (this waits for the map worker)."""
        count = self.frontend.status().reinitialisations
        if count == self._reinitialisations:
            return
        self._reinitialisations = count
        if self.cfg.backend.enabled:
            self._apply_corrections(self.map.drain())  # corrections of the old segment, before it closes
            self.map.new_segment()

    @staticmethod
    def _tracking_lost(status: FrontendStatus) -> dict[str, Any]:
        return {"count": status.lost_frames, "frames": list(status.lost_frame_ids),
                "reinitialisations": status.reinitialisations}

    def _close(self) -> None:
        self.viewer.close()
        try:
            self.map.close()
        except Exception:  # noqa: BLE001
            log.exception("closing the map")
        logging.getLogger("dinovo_slam").removeHandler(self._log_handler)
        self._log_handler.close()
