"""The SLAM pipeline: reader -> frontend -> backend (-> loop) -> outputs. `run()` is a list of steps.

Whatever happens (Ctrl-C, an error in the middle), the run folder receives the trajectory so far, the
effective config, the metrics and the log.
"""
from __future__ import annotations

import logging
import random
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import Config, save_config
from .errors import TrajectoryError
from .data import open_sequence
from .progress import track
from .run_folder import attach_log_file, create_run_folder, write_json
from .trajectory import Trajectory, write_kitti, write_tum
from .types import FactorBatch, Frame

log = logging.getLogger("dinovo_slam.pipeline")

FEEDBACK_FRACTION = 0.05  # backend/frontend disagreement (fraction of the compared path) that triggers feedback


def resolve_device(name: str) -> str:
    """`auto` becomes cuda when a GPU is usable, else cpu (torch imported here, never at package import)."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("runtime.device=cuda but no CUDA device is available (use runtime.device=cpu)")
    return name


def seed_everything(seed: int, threads: int) -> None:
    import cv2
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if threads > 0:
        torch.set_num_threads(threads)
        cv2.setNumThreads(threads)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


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
        seed_everything(cfg.runtime.seed, cfg.runtime.threads)
        self.device = resolve_device(cfg.runtime.device)
        # built before the run folder: missing weights or a bad device leave no empty run behind
        self.frontend = self._build_frontend()
        self.backend = self._build_backend()
        self.viewer = self._build_viewer()
        self.loop = self._build_loop()
        self.run_dir = create_run_folder(self.out or cfg.output.dir or Path("runs") / self.sequence.name)
        self._log_handler = attach_log_file(self.run_dir)
        logging.getLogger("evo").setLevel(logging.WARNING)
        save_config(cfg, self.run_dir / "config.yaml")
        log.info("run folder %s; reading %s", self.run_dir, self.data)
        self.timestamps: dict[int, float] = {}
        self.gt: dict[int, np.ndarray] = {}
        self.skipped: list[int] = []
        self.feedbacks = 0
        self._start_map_record()
        self.status, self.error = "ok", None
        self.t_start = time.perf_counter()
        try:
            self._process_frames()
            self._hand_over(self.frontend.finish())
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

    def _build_backend(self):
        if not self.cfg.backend.enabled:
            return None
        from .backend import IsamBackend

        return IsamBackend(self.cfg.backend, self.sequence.intrinsics)

    # --- loop closure (dinovo_slam.loop): observe frames and batches, correct after backend updates ----------
    def _build_loop(self):
        from .loop import build_loop_closer

        solver = None
        if self.cfg.loop.classical and self.cfg.backend.enabled:
            from .backend.pose_graph import optimize_pose_graph as solver
        loop_cfg = self.cfg.loop if self.cfg.backend.enabled else self.cfg.loop.model_copy(
            update={"classical": False, "proximity": False})  # loops act on the backend's map
        flow = getattr(self.frontend, "flow_estimator", None)
        return build_loop_closer(loop_cfg, self.sequence.intrinsics, self.cfg.runtime.seed, solver,
                                 flow() if callable(flow) else None)

    def _close_loops(self, batch: FactorBatch) -> None:
        """Hand the batch to the loop module, then let it close loops on the keyframes now in the backend
        (a correction re-seeds the backend and moves the frontend window)."""
        self.loop.observe_batch(batch)
        self.loop.after_update(self.backend, self.frontend)

    def _report_loops(self, metrics: dict[str, Any]) -> None:
        if self.loop.enabled:
            metrics["loop_closures"] = self.loop.summary(metrics.get("sim3_scale"))
            metrics["loop_stats"] = self.loop.stats()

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
        self.loop.observe_frame(frame)
        batch = self.frontend.track(frame)
        self._check_frontend_finite(frame.index, batch)
        self.viewer.on_frame(frame, self.frontend, self.backend)
        self._hand_over(batch)
        self._follow_reinitialisation()

    def _hand_over(self, batch: FactorBatch) -> None:
        if self.backend is None or batch.num_edges == 0:
            return
        self.backend.add(batch)
        self._record_map(batch)
        self._check_backend_finite(batch)
        self._close_loops(batch)
        if self.cfg.backend.feedback and not self.cfg.backend.asynchronous:
            self._feed_back()

    def _feed_back(self) -> None:
        """Move the frontend's window to the backend's estimate when the two disagree by much.

        Without loop closure they agree to a fraction of a percent and nothing happens; a large correction
        (e.g. after a loop constraint) must reach the window, or the frontend would keep building on the
        old estimate.
        """
        live = self.frontend.window_poses_wc()
        common = [f for f in self.backend.frame_ids() if f in live]
        if len(common) < 2:
            return
        ours = {f: live[f] for f in common}
        theirs = self.backend.poses_wc(common)
        centres = np.array([ours[f][:3, 3] for f in sorted(common)])
        extent = float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum())
        worst = max(float(np.linalg.norm(ours[f][:3, 3] - theirs[f][:3, 3])) for f in common)
        if extent > 0 and worst > FEEDBACK_FRACTION * extent:
            log.info("backend correction of %.3f (window extent %.3f): moving the frontend window", worst, extent)
            self.frontend.apply_correction(theirs)
            self.feedbacks += 1

    # --- outputs -------------------------------------------------------------------------------------
    def _final_keyframe_poses(self) -> dict[int, np.ndarray] | None:
        if self.backend is None:
            return None
        try:
            self.backend.flush()
            current = {f: self.backend.pose_wc(f) for f in self.backend.frame_ids()}
            return {**self._segment_poses, **current}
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
        metrics["backend_feedbacks"] = self.feedbacks
        traj = None
        try:
            traj = self._trajectory()
            fstats = self.frontend.stats()
            metrics["initialized"] = bool(fstats.get("initialized", True))
            metrics["keyframes"] = len(self.frontend.keyframe_poses_wc())
            metrics["frontend_stats"] = fstats
            metrics["tracking_lost"] = self._tracking_lost(fstats)
            if self.backend is not None:
                metrics["backend_stats"] = self.backend.stats()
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
        except Exception as exc:  # noqa: BLE001 - metrics.json must still be written
            log.exception("writing outputs failed")
            metrics["output_error"] = f"{type(exc).__name__}: {exc}"
        write_json(self.run_dir / "metrics.json", metrics)
        return RunResult(self.run_dir, metrics, traj, self.status, self.error)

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
        if self.backend is None:
            return
        from .map_io import MAP_FILE, build_map, merge_estimates, save_map, write_ply

        est = merge_estimates([*self._segment_maps, self.backend.estimate()])
        if est.points_w.shape[0] == 0:
            return

        write_ply(self.run_dir / "map.ply", est.points_w, est.point_rgb)
        if self.image_size is not None:  # map.npz: what `dinovo export` builds its files from
            save_map(self.run_dir / MAP_FILE, build_map(est, self.sequence.intrinsics, self.image_size,
                                                        self.observations))

    # --- map record, finiteness guards, live view, tracking loss (tools around the core) -------------
    def _start_map_record(self) -> None:
        from .map_io import ObservationLog

        self.observations = ObservationLog(self.cfg.backend.min_weight)
        self._segment_poses: dict[int, np.ndarray] = {}  # final poses of map segments before a tracking loss
        self._segment_maps: list = []  # their final estimates (for map.ply / map.npz)
        self._reinitialisations = 0
        self.image_size: tuple[int, int] | None = None
        self.current_frame: int | None = None

    def _record_map(self, batch: FactorBatch) -> None:
        if self.cfg.output.save_map:
            self.observations.add(batch)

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

    def _check_backend_finite(self, batch: FactorBatch) -> None:
        """The backend's poses of the frames a batch touched must stay finite (checked after each add)."""
        if self.cfg.backend.asynchronous:  # reading back would wait for the worker: checked at the end
            return
        from .errors import EstimateError

        frames = sorted(set(batch.pose_guesses_wc) & set(self.backend.frame_ids()))
        for f, T in self.backend.poses_wc(frames).items():
            if not np.isfinite(T).all():
                where = "the end" if self.current_frame is None else f"frame {self.current_frame}"
                raise EstimateError(f"{where}: the backend's pose of keyframe {f} is not finite")

    def _follow_reinitialisation(self) -> None:
        """After the frontend re-initialised (tracking lost), the new map shares no observation with the
        old one: it gets a backend of its own (own gauge and scale priors, at the frontend's continued
        poses), and the finished segment's estimate is kept for the outputs."""
        count = int(self.frontend.stats().get("reinitialisations", 0))
        if count == self._reinitialisations:
            return
        self._reinitialisations = count
        if self.backend is None:
            return
        self.backend.flush()
        est = self.backend.estimate()
        self._segment_poses.update(est.poses_wc)
        self._segment_maps.append(est)
        log.info("tracking lost: map segment %d closed (%d keyframes, %d points); new backend",
                 len(self._segment_maps), len(est.poses_wc), est.points_w.shape[0])
        self.backend.close()
        self.backend = self._build_backend()

    @staticmethod
    def _tracking_lost(fstats: dict[str, Any]) -> dict[str, Any]:
        frames = list(fstats.get("lost_frame_ids", []))
        return {"count": int(fstats.get("lost_frames", len(frames))), "frames": frames,
                "reinitialisations": int(fstats.get("reinitialisations", 0))}

    def _close(self) -> None:
        self.viewer.close()
        if self.backend is not None:
            try:
                self.backend.close()
            except Exception:  # noqa: BLE001
                log.exception("closing the backend")
        logging.getLogger("dinovo_slam").removeHandler(self._log_handler)
        self._log_handler.close()
