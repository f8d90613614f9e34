"""The map side of a run: the iSAM2 backend and the loop module, fed the frontend's frozen batches.

`MapService` does the work. The pipeline holds it through a handle with one interface:
- `InlineMap` runs it on the pipeline's thread (`backend.process=false`): a loop correction is applied to
  the frontend right after the batch that produced it, and the frontend waits for every iSAM2 update;
- `MapProcess` (dinovo_slam/map_process.py) runs it in a worker process (`backend.process=true`, the
  default): the frontend never waits for it unless the worker falls more than `backend.process_lag_frames`
  frames behind.

The service is the only writer of the graph: the loop module reads the map through `MapReader` (a read-only
`MapView`, loop/interfaces.py) and asks the service for every write (`MapWriter`: observations, pose
constraints, factor removal, a correction). The run's one observation store (`map_io.ObservationLog`) lives
here too: the loop detectors read it, and map.npz is built from it (`observations`).

A correction travels back as each backend frame's pose before and after it, so it can be applied to a frontend window that has moved on since it was computed, and
batches the frontend made before it learned of a correction are moved the same way before they enter the
corrected map.
"""
from __future__ import annotations

import bisect
import dataclasses
import logging
import os
import time
import resource
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from .config import Config
from .errors import EstimateError
from .map_io import ObservationLog
from .types import Estimate, FactorBatch, FlowEstimator, Intrinsics

log = logging.getLogger("dinovo_slam.mapping")
UNBOUNDED_WARN_KEYFRAMES = 1000  # keyframes in iSAM2 without active_keyframes before the run warns (once)


@dataclass
class Correction:
    """What the loop module's corrections after one batch did to the backend's poses."""

    batch_seq: int  # the batch (in submission order, from 0) after which it was computed
    before_wc: dict[int, np.ndarray]  # frame id -> T_wc before the correction
    after_wc: dict[int, np.ndarray]  # and after it
    loops: int  # how many loop corrections it combines (usually 1)

    def _anchor(self, frame: int, keys: list[int]) -> int:
        """The newest frame the correction knows (`keys`, sorted) at or before `frame` (the oldest, for an
        older frame)."""
        if frame in self.after_wc:
            return frame
        i = bisect.bisect_right(keys, frame)
        return keys[i - 1] if i > 0 else keys[0]

    def move(self, poses_wc: Mapping[int, np.ndarray]) -> dict[int, np.ndarray]:
        """Poses made before the correction (one consistent set: a window, a batch's guesses), in the
        corrected map: a frame the correction knows takes its corrected pose; any other keeps its pose
        relative to its anchor frame (`_anchor`), as given in `poses_wc` when it is there (so the set's own
        relative poses survive), else as the backend had it.

        Depths are not rescaled by the Sim(3) scale (measured on a revisiting drive: rescaling the window's
        depths and offsets with it raised the ATE from 0.54 m to 7.3 m; the window BA re-balances them)."""
        keys = sorted(self.after_wc)
        out = {}
        for f, T in poses_wc.items():
            g = self._anchor(f, keys)
            if g == f:
                out[f] = self.after_wc[f]
            else:
                ref = poses_wc[g] if g in poses_wc else self.before_wc[g]
                out[f] = self.after_wc[g] @ np.linalg.inv(ref) @ T
        return out


def move_window(frontend: Any, correction: Correction) -> None:
    """Move the frontend's live window into the corrected map."""
    if not correction.after_wc:
        return
    window = frontend.window_poses_wc()
    if window:
        frontend.apply_correction(correction.move(window))


def moved_batch(batch: FactorBatch, correction: Correction) -> FactorBatch:
    """A batch made before the frontend applied `correction`, with its pose guesses moved into the
    corrected map (its new patches are placed from their host's guess, so they move too)."""
    if not correction.after_wc or not batch.pose_guesses_wc:
        return batch
    return dataclasses.replace(batch, pose_guesses_wc=correction.move(batch.pose_guesses_wc))


def current_rss_mb() -> float:
    """This process's resident memory now (MiB; Linux /proc, else the peak)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return peak_rss_mb()


def peak_rss_mb() -> float:
    """This process's peak resident memory (MiB): the pipeline's and, in the worker, the map's."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class MapReader:
    """The map as loop detection reads it (loop/interfaces.py `MapView`): the current segment's backend, read
    only, and the observation store."""

    def __init__(self, service: "MapService") -> None:
        self._service = service

    @property
    def _backend(self):
        return self._service.backend

    def has_frame(self, frame_id: int) -> bool:
        return self._backend.has_frame(frame_id)

    def frame_ids(self) -> list[int]:
        return self._backend.frame_ids()

    def pose_wc(self, frame_id: int) -> np.ndarray:
        return self._backend.pose_wc(frame_id)

    def poses_wc(self, frame_ids) -> dict[int, np.ndarray]:
        return self._backend.poses_wc(frame_ids)

    def points_w(self, patch_ids) -> np.ndarray:
        return self._backend.points_w(patch_ids)

    def is_frozen(self, patch_ids) -> np.ndarray:
        return self._backend.is_frozen(patch_ids)

    def is_retired(self, frame_id: int) -> bool:
        return self._backend.is_retired(frame_id)

    def frame_scales(self, frame_ids) -> dict[int, float]:
        return self._backend.frame_scales(frame_ids)

    def pose_graph_edges(self) -> dict[tuple[int, int], np.ndarray]:
        return self._backend.pose_graph_edges()

    def observed_in(self, frame_id: int) -> tuple[np.ndarray, np.ndarray]:
        return self._service.observations.in_frame(frame_id)

    def hosted_by(self, frame_id: int) -> tuple[np.ndarray, np.ndarray] | None:
        return self._service.observations.hosted_by(frame_id)

    def host_frames(self, start: int = 0) -> list[int]:
        return self._service.observations.host_frames(start)


class MapService:
    """The backend (one per map segment: tracking loss starts a new one), the loop module and the run's
    observation store. Implements the loop module's `MapWriter`: nothing else writes the graph."""

    def __init__(self, cfg: Config, intrinsics: Intrinsics, flow: FlowEstimator | None = None) -> None:
        self.cfg = cfg
        self.intrinsics = intrinsics
        self.backend = self._build_backend()
        self.loop = self._build_loop(flow)
        self.observations = ObservationLog(cfg.backend.min_weight)
        # the loop detectors read it, and map.npz is built from it
        self._keep_observations = self.loop.enabled or cfg.output.save_map
        self.view = MapReader(self)
        self.corrections: list[Correction] = []
        self.segment_poses: dict[int, np.ndarray] = {}  # final poses of segments before a tracking loss
        self.segment_maps: list[Estimate] = []
        self._batches = 0
        self._since_retirement = 0  # batches since retirement was last due (freeze_every)
        self._warned_unbounded = False
        self._gathered: list[FactorBatch] = []  # batches waiting for one iSAM2 update (backend.update_every)
        self._before: dict[int, np.ndarray] | None = None
        self._after: dict[int, np.ndarray] | None = None
        self._loops_in_batch = 0
        self.timeline: list[dict[str, Any]] = []  # per batch (_record_timeline)

    # --- construction ---------------------------------------------------------------------------------
    def _build_backend(self):
        if not self.cfg.backend.enabled:
            return None
        from .backend import IsamBackend

        return IsamBackend(self.cfg.backend, self.intrinsics)

    def _build_loop(self, flow: FlowEstimator | None):
        from .loop import build_loop_closer

        cfg = self.cfg
        solver = None
        if cfg.loop.classical and cfg.backend.enabled:
            from .backend.pose_graph import optimize_pose_graph as solver
        loop_cfg = cfg.loop if cfg.backend.enabled else cfg.loop.model_copy(
            update={"classical": False, "proximity": False})  # loops act on the backend's map
        return build_loop_closer(loop_cfg, self.intrinsics, cfg.runtime.seed, solver, flow, cfg.backend.min_weight)

    @property
    def loop_enabled(self) -> bool:
        return self.loop.enabled

    # --- inputs ---------------------------------------------------------------------------------------
    def observe_frame(self, index: int, gray: np.ndarray) -> None:
        self.loop.observe_gray(index, gray)

    def add_batch(self, batch: FactorBatch, frame: int | None, applied: int) -> Correction | None:
        """Insert a batch (with the ones gathered before it: `backend.update_every`), then let the loop
        module close loops on it.

        `frame`: the frame being tracked when the batch was made (None: the end), for error messages.
        `applied`: how many of this service's corrections the frontend had applied when it made the batch;
        the later ones are not in its pose guesses yet and are applied to them here.
        Returns the correction the loop module made after this batch, if any (None while it is gathered).
        """
        seq = self._batches
        self._batches += 1
        if self.backend is None or batch.num_edges == 0:
            return None
        for c in self.corrections[applied:]:
            batch = moved_batch(batch, c)
        # no correction can happen while batches are gathered (one is only made after an update), so every
        # gathered batch is already in the current map's frame
        self._gathered.append(batch)
        self._since_retirement += 1
        if len(self._gathered) < self.cfg.backend.update_every:
            return None
        return self._insert_gathered(seq, frame, applied)

    def flush(self) -> None:
        """Insert the batches still gathered for the next update (backend.update_every): before the end of
        a run's map and before a new segment. A correction it makes is kept with the map, not sent on."""
        if self._gathered and self.backend is not None:
            self._insert_gathered(self._batches - 1, None, len(self.corrections))

    def _insert_gathered(self, seq: int, frame: int | None, applied: int) -> Correction | None:
        batch = FactorBatch.concat(self._gathered)
        self._gathered = []
        t0, n_records = time.perf_counter(), len(self.backend.records)
        loop_marks = {k: len(self.loop.timings.get(k, ())) for k in ("proximity", "correction", "retired_links")}
        self.backend.add(batch)
        self._check_finite(batch, frame)
        t_add = time.perf_counter()
        self._retire_old_keyframes()
        self._warn_if_unbounded()
        t_retire = time.perf_counter()
        if self._keep_observations:
            self.observations.add(batch)
        self._before = self._after = None
        self._loops_in_batch = 0
        # a classical loop is only closed on a map the frontend has caught up with: corrections computed
        # while earlier ones are still on their way to the frontend would stack on stale data
        self.loop.corrections_allowed = applied >= len(self.corrections)
        self.loop.after_update(self.view, self)
        self._record_timeline(seq, batch, frame, t0, t_add, t_retire, n_records, loop_marks)
        if self._before is None or self._after is None:
            return None
        before = {f: T for f, T in self._before.items() if f in self._after}
        correction = Correction(seq, before, {f: self._after[f] for f in before}, self._loops_in_batch)
        self.corrections.append(correction)
        return correction

    def _record_timeline(self, seq: int, batch: FactorBatch, frame: int | None, t0: float, t_add: float,
                         t_retire: float, n_records: int, loop_marks: dict[str, int]) -> None:
        """One row of `timeline` per batch: where the map worker's time and memory go (benchmarks/long_run.py)."""
        recs = self.backend.records[n_records:]
        upd = [r.seconds for r in recs if r.kind in ("batch", "constraint", "remove", "recovery", "regauge")]
        new = {k: float(sum(self.loop.timings.get(k, [])[n:])) for k, n in loop_marks.items()}
        stats = self.backend.sizes()
        self.timeline.append(dict(
            batch=seq, frame=-1 if frame is None else int(frame),
            newest_keyframe=int(max(batch.pose_guesses_wc)) if batch.pose_guesses_wc else -1,
            add_s=round(t_add - t0, 5), retire_s=round(t_retire - t_add, 5),
            loop_s=round(time.perf_counter() - t_retire, 5),
            isam_update_max_s=round(max(upd), 5) if upd else 0.0, isam_update_total_s=round(sum(upd), 5),
            reseed_s=round(sum(r.seconds for r in recs if r.kind == "reseed"), 5),
            proximity_s=round(new["proximity"], 5),
            correction_s=round(new["correction"] + new["retired_links"], 5),  # classical, or to retired frames
            loops=self._loops_in_batch, frames=stats["frames"], landmarks=stats["landmarks"],
            frozen=stats["frozen_landmarks"], retired=stats["retired_frames"], factors=stats["factors"],
            rss_mb=round(current_rss_mb(), 1)))

    def _warn_if_unbounded(self) -> None:
        """Once, when every keyframe stays in iSAM2 (backend.active_keyframes=0) and they pass
        UNBOUNDED_WARN_KEYFRAMES: from there each update and loop correction costs more with every keyframe
        (a KITTI 00-sized drive does not fit in 24 GB; RESULTS.md, third round)."""
        if self._warned_unbounded or self.cfg.backend.active_keyframes > 0:
            return
        n = self.backend.sizes()["frames"]
        if n >= UNBOUNDED_WARN_KEYFRAMES:
            self._warned_unbounded = True
            log.warning("%d keyframes in iSAM2 and backend.active_keyframes=0: the map's time and memory now "
                        "grow with every keyframe; for long drives use -c kitti_loop_long or --set "
                        "backend.active_keyframes=200 (benchmarks/RESULTS.md)", n)

    def _retire_old_keyframes(self) -> None:
        """Every `freeze_every` batches (checked at each update), keyframes older than the newest
        `active_keyframes` leave iSAM2 with their landmarks (IsamBackend.retire_before): iSAM2's cost stays
        bounded on long drives."""
        b = self.cfg.backend
        if b.active_keyframes <= 0 or self._since_retirement < b.freeze_every:
            return
        self._since_retirement = 0
        frames = self.backend.frame_ids()
        if len(frames) > b.active_keyframes:  # its time is in the timeline (retire_s)
            self.backend.retire_before(frames[-b.active_keyframes])

    # --- the loop module's writes (loop/interfaces.py MapWriter) ----------------------------------------
    def add_observations(self, batch: FactorBatch) -> list[int]:
        return list(self.backend.add(batch))

    def add_pose_constraints(self, constraints) -> list[int]:
        return list(self.backend.add_pose_constraints(constraints))

    def remove_factors(self, indices) -> None:
        self.backend.remove_factors(indices)

    def correct(self, poses_wc: Mapping[int, np.ndarray], scales: Mapping[int, float], constraints) -> list[int]:
        """A Sim(3) correction of the whole map (IsamBackend.reseed) with the constraints that caused it; the
        backend's poses before and after it go to the frontend with this batch's acknowledgement."""
        frames = self.backend.frame_ids()
        before = self.backend.poses_wc(frames)
        b = self.cfg.backend
        # the re-seed rebuilds the region anyway: the frames beyond the newest active_keyframes retire in it
        # (instead of a retirement rebuilding the region again soon after; backend.retire_with_correction)
        sizes = self.backend.sizes()
        boundary = frames[-b.active_keyframes] if b.active_keyframes > 0 and b.retire_with_correction is not None \
            and sizes["frames"] - b.active_keyframes >= b.retire_with_correction else None
        retired = sizes["retired_frames"]
        ids = list(self.backend.reseed(poses_wc, scales, constraints, retire_before=boundary))
        if self.backend.sizes()["retired_frames"] > retired:
            self._since_retirement = 0
        if self._before is None:  # several corrections after one batch: from before the first to after the last
            self._before = before
        # a change of world frame (backend.rigid_correction_steps) leaves iSAM2's region where it was, to be
        # pulled to the corrected poses by the loop's constraint: the frontend takes those at once
        self._after = {**self.backend.poses_wc(frames), **self.backend.correction_targets}
        self._loops_in_batch += 1
        return ids

    def _check_finite(self, batch: FactorBatch, frame: int | None) -> None:
        """The backend's poses of the frames a batch touched must stay finite (checked after each add)."""
        frames = sorted(set(batch.pose_guesses_wc) & set(self.backend.frame_ids()))
        for f, T in self.backend.poses_wc(frames).items():
            if not np.isfinite(T).all():
                where = "the end" if frame is None else f"frame {frame}"
                raise EstimateError(f"{where}: the backend's pose of keyframe {f} is not finite")

    def new_segment(self) -> None:
        """After a tracking loss the new map shares no observation with the old one: it gets a backend of
        its own (own gauge and scale priors); the finished segment's estimate is kept for the outputs."""
        if self.backend is None:
            return
        self.flush()
        self.backend.flush()
        est = self.backend.estimate()
        self.segment_poses.update(est.poses_wc)
        self.segment_maps.append(est)
        log.info("tracking lost: map segment %d closed (%d keyframes, %d points); new backend",
                 len(self.segment_maps), len(est.poses_wc), est.points_w.shape[0])
        self.backend.close()
        self.backend = self._build_backend()
        self.loop.new_map()

    def finish(self) -> float:
        """After the last batch, before the outputs: `backend.final_refine` Gauss-Newton iterations over the
        whole graph (IsamBackend.refine). Returns the seconds it took."""
        self.flush()
        if self.backend is None or self.cfg.backend.final_refine <= 0:
            return 0.0
        t0 = time.perf_counter()
        self.backend.refine(self.cfg.backend.final_refine)
        return time.perf_counter() - t0

    # --- outputs --------------------------------------------------------------------------------------
    def keyframe_poses(self) -> dict[int, np.ndarray] | None:
        """The backend's final keyframe poses, every segment (None without a backend)."""
        if self.backend is None:
            return None
        self.flush()
        self.backend.flush()
        current = {f: self.backend.pose_wc(f) for f in self.backend.frame_ids()}
        return {**self.segment_poses, **current}

    def estimate(self) -> Estimate | None:
        """The current segment's estimate (the live viewer's map)."""
        return None if self.backend is None else self.backend.estimate()

    def full_estimate(self) -> Estimate | None:
        """Every segment's final estimate in one (for map.ply / map.npz)."""
        if self.backend is None:
            return None
        self.flush()
        from .map_io import merge_estimates

        return merge_estimates([*self.segment_maps, self.backend.estimate()])

    def backend_stats(self) -> dict[str, Any] | None:
        return None if self.backend is None else self.backend.stats()

    def loop_summary(self, metres_per_unit: float | None) -> list[dict[str, Any]]:
        return self.loop.summary(metres_per_unit)

    def observation_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every observation of the run (point, frame, pixel): what map.npz is built from."""
        return self.observations.arrays()

    def loop_stats(self) -> dict[str, Any]:
        return self.loop.stats()

    def peak_rss_mb(self) -> float:
        return peak_rss_mb()

    def timeline_rows(self) -> list[dict[str, Any]]:
        return self.timeline

    def close(self) -> None:
        if self.backend is not None:
            self.backend.close()


class MapHandle(Protocol):
    """Everything the pipeline (and the viewer: `estimate`) uses of the map, in either mode: `InlineMap`
    runs the service on the pipeline's thread, `MapProcess` (dinovo_slam/map_process.py) in a worker."""

    mode: str  # "inline" | "process"
    loop_enabled: bool

    def observe_frame(self, index: int, gray: np.ndarray) -> None: ...
    def submit(self, batch: FactorBatch, frame: int | None, count: int) -> None: ...
    def due(self, count: int) -> list[Correction]: ...
    def drain(self) -> list[Correction]: ...
    def take_blocked_s(self) -> float: ...
    def finish(self) -> float: ...
    def new_segment(self) -> None: ...
    def estimate(self) -> Estimate | None: ...
    def full_estimate(self) -> Estimate | None: ...
    def keyframe_poses(self) -> dict[int, np.ndarray] | None: ...
    def backend_stats(self) -> dict[str, Any] | None: ...
    def loop_summary(self, metres_per_unit: float | None) -> list[dict[str, Any]]: ...
    def observation_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...
    def loop_stats(self) -> dict[str, Any]: ...
    def timeline_rows(self) -> list[dict[str, Any]]: ...
    def worker_peak_rss_mb(self) -> float | None: ...
    def stats(self) -> dict[str, Any]: ...
    def close(self) -> None: ...


class InlineMap:
    """The map service on the pipeline's thread (`backend.process=false`); implements `MapHandle`."""

    mode = "inline"

    def __init__(self, cfg: Config, intrinsics: Intrinsics, flow: FlowEstimator | None = None) -> None:
        self.service = MapService(cfg, intrinsics, flow)
        self.loop_enabled = self.service.loop_enabled
        self._due: list[Correction] = []
        self.applied = 0
        self._blocked_s = 0.0  # inline, the frontend is blocked for every map update it submits

    def observe_frame(self, index: int, gray: np.ndarray) -> None:
        self.service.observe_frame(index, gray)

    def submit(self, batch: FactorBatch, frame: int | None, count: int) -> None:
        t0 = time.perf_counter()
        c = self.service.add_batch(batch, frame, self.applied)
        self._blocked_s += time.perf_counter() - t0
        if c is not None:
            self._due.append(c)

    def take_blocked_s(self) -> float:
        """Seconds the frontend was blocked on the map since the last call (the timeline's map_wait_s)."""
        out, self._blocked_s = self._blocked_s, 0.0
        return out

    def due(self, count: int) -> list[Correction]:
        """Corrections the frontend must apply now (inline: every one made so far)."""
        out, self._due = self._due, []
        self.applied += len(out)
        return out

    def drain(self) -> list[Correction]:
        return self.due(0)

    def finish(self) -> float:
        return self.service.finish()

    def new_segment(self) -> None:
        self.service.new_segment()

    def estimate(self) -> Estimate | None:
        return self.service.estimate()

    def full_estimate(self) -> Estimate | None:
        return self.service.full_estimate()

    def keyframe_poses(self) -> dict[int, np.ndarray] | None:
        return self.service.keyframe_poses()

    def backend_stats(self) -> dict[str, Any] | None:
        return self.service.backend_stats()

    def loop_summary(self, metres_per_unit: float | None) -> list[dict[str, Any]]:
        return self.service.loop_summary(metres_per_unit)

    def observation_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.service.observation_arrays()

    def loop_stats(self) -> dict[str, Any]:
        return self.service.loop_stats()

    def timeline_rows(self) -> list[dict[str, Any]]:
        return self.service.timeline_rows()

    def worker_peak_rss_mb(self) -> float | None:
        return None  # no worker: the pipeline's own peak_rss_mb covers the map

    def stats(self) -> dict[str, Any]:
        return {"mode": self.mode, "corrections_applied": self.applied}

    def close(self) -> None:
        self.service.close()


def open_map(cfg: Config, intrinsics: Intrinsics, flow: FlowEstimator | None = None) -> MapHandle:
    """The pipeline's map: in a worker process (`backend.process`, the default) or on its own thread."""
    if cfg.backend.enabled and cfg.backend.process:
        from .map_process import MapProcess

        return MapProcess(cfg, intrinsics, flow)
    return InlineMap(cfg, intrinsics, flow)
