"""The loop module the pipeline talks to: it sees frames and frozen batches, and after each backend update
closes loops on the keyframes whose structure has reached the backend.

Flow (on the caller's thread: the pipeline runs it with the backend in the map worker process,
dinovo_slam/map_process.py; costs in benchmarks/loop_closure.py):
1. `observe_frame(frame)`: ORB + TF-IDF vector of every tracked frame (keyframe status is only known later)
   and, for proximity, the grey image.
2. `observe_batch(batch)`: remembers where each patch was observed (frame, pixel): map depths for ORB
   keypoints come from these observations and the backend's points.
3. `after_update(backend, on_correction)`: keyframes whose own patches are now in the backend are processed
   in order: retrieval -> temporal consistency -> verification -> plausibility -> (a loop the map already
   agrees with, `loop.correct_min_steps`: its pose constraint only) -> Sim(3) pose graph ->
   `backend.reseed` + a robust pose constraint in the backend + `on_correction(before, after)` (the
   backend's poses before and after: the caller moves the frontend window with them; while
   `corrections_allowed` is False no classical loop is closed); and every
   `proximity_every` keyframes, proximity edges (loop/proximity.py) go into the backend as one batch.
   Loops whose constraint later disagrees with the map are removed from the backend by factor index.

The backend is used through its public methods only (no import of it or of a frontend); the Sim(3)
pose-graph solver is handed in by the pipeline.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import re
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dinovo_slam.config import LoopConfig
from dinovo_slam.types import FactorBatch, Frame, Intrinsics, LoopConstraint

from .classical import ClassicalDetector
from .vocabulary import Vocabulary, to_gray

log = logging.getLogger("dinovo_slam.loop")

# called after a correction with the backend's poses (T_wc per frame) before and after it
CorrectionHandler = Callable[[dict[int, np.ndarray], dict[int, np.ndarray]], None]

LOOP_ROT_SIGMA = 0.01  # rad: the loop's pose constraint in the backend after a correction
LOOP_TRANS_SIGMA_FRACTION = 0.02  # of the loop's translation length, at least LOOP_TRANS_SIGMA_MIN
LOOP_TRANS_SIGMA_MIN = 0.05  # map units
INCONSISTENT_FACTOR = 3.0  # a kept loop whose error exceeds this times the plausibility bound is removed
LOOP_RESIDUAL_MAX = 5.0  # whitened pose-graph residual (in edge sigmas) above which loops disagree


def in_current_units(c: LoopConstraint, scales: dict[int, float]) -> LoopConstraint:
    """A kept constraint in the map's present units: corrections since it was measured scaled frame i's
    structure by k_i and frame j's by k_j, so its translation (in frame i's units) scales by k_i and its
    relative scale (p_i = s R p_j + t) by k_i / k_j. Without this, kept loops drift out of agreement as the
    map is rescaled and the pose graph ends up removing true loops as conflicting."""
    k_i = scales.get(c.frame_i, 1.0) / c.scale_i
    k_j = scales.get(c.frame_j, 1.0) / c.scale_j
    if k_i == 1.0 and k_j == 1.0:
        return c
    return dataclasses.replace(c, translation=np.asarray(c.translation) * k_i, scale=c.scale * k_i / k_j,
                               scale_i=c.scale_i * k_i, scale_j=c.scale_j * k_j)


def rotation_angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


@dataclass
class AcceptedLoop:
    constraint: LoopConstraint
    score: float
    correction_map: float  # how far the pose graph moved the newer frame (map units; monocular scale)
    correction_deg: float
    factor_ids: list[int] = field(default_factory=list)
    removed: bool = False
    corrected: bool = True  # False: it agreed with the map and went in as a constraint, without a pose graph

    def as_dict(self, metres_per_unit: float | None = None) -> dict[str, Any]:
        c = self.constraint
        out = dict(frame_i=c.frame_i, frame_j=c.frame_j, inliers=c.inliers, source=c.source,
                   score=round(self.score, 4), scale=round(float(c.scale), 5),
                   correction_map_units=round(self.correction_map, 4), correction_deg=round(self.correction_deg, 3),
                   corrected=self.corrected, removed=self.removed)
        if metres_per_unit is not None:  # known with ground truth (the Sim(3) alignment's scale)
            out["correction_m"] = round(self.correction_map * metres_per_unit, 4)
        return out


class LoopCloser:
    def __init__(self, cfg: LoopConfig, intrinsics: Intrinsics, solve_pose_graph: Callable, seed: int = 0,
                 proximity: Any = None, min_weight: float = 0.05) -> None:
        self.cfg = cfg
        self.min_weight = min_weight  # the backend's: weaker observations are not in the map, give no depth
        self.intrinsics = intrinsics
        self.solve_pose_graph = solve_pose_graph
        self.classical = (ClassicalDetector(cfg, intrinsics, Vocabulary.load(cfg.vocabulary), seed)
                          if cfg.classical else None)
        self.proximity = proximity  # a ProximityDetector (loop/proximity.py) or None
        self.obs: dict[int, list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)  # frame -> (pids, xy)
        self.frozen_hosts: set[int] = set()
        self.hosted: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # host frame -> its patches (ids, pixels)
        self.processed: list[int] = []
        self._done: set[int] = set()
        self._backend = None
        self._archived: list[AcceptedLoop] = []
        self.loops: list[AcceptedLoop] = []
        self.retired_links: list[LoopConstraint] = []  # proximity pairs to retired frames: pose-graph edges
        self.rejected: list[dict[str, Any]] = []
        self.timings: dict[str, list[float]] = defaultdict(list)
        self._since_loop = 10**9
        self.corrections_allowed = True  # False while the last correction has not reached the frontend
        self._since_proximity = 0

    @property
    def enabled(self) -> bool:
        return self.classical is not None or self.proximity is not None

    # --- inputs ---------------------------------------------------------------------------------------
    def observe_frame(self, frame: Frame) -> None:
        if self.enabled:
            self.observe_gray(frame.index, to_gray(frame.image))

    def observe_gray(self, index: int, gray: np.ndarray) -> None:
        """`observe_frame` for a frame already converted to grey (what the map worker process is sent)."""
        if not self.enabled:
            return
        t0 = time.perf_counter()
        if self.classical is not None:
            self.classical.observe(int(index), gray)
        if self.proximity is not None:
            self.proximity.observe(int(index), gray)
        self.timings["observe"].append(time.perf_counter() - t0)

    def observe_batch(self, batch: FactorBatch) -> None:
        if not self.enabled or (batch.num_edges == 0 and batch.new_patch_ids.size == 0):
            return
        strong = batch.weight.min(axis=1) >= self.min_weight if batch.num_edges else np.zeros(0, bool)
        for f in np.unique(batch.target_frame[strong]):
            m = strong & (batch.target_frame == f)
            self.obs[int(f)].append((batch.patch_ids[m], batch.target_xy[m]))
        for h in np.unique(batch.new_patch_host):
            m = batch.new_patch_host == h
            self.obs[int(h)].append((batch.new_patch_ids[m], batch.new_patch_xy[m]))
            self.hosted[int(h)] = (batch.new_patch_ids[m], batch.new_patch_xy[m])
            self.frozen_hosts.add(int(h))

    # --- map access -------------------------------------------------------------------------------------
    def depth_samples(self, backend, fid: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixels in frame `fid` where map points were observed, and those points' depths in `fid`."""
        if not self.obs.get(fid) or not backend.has_frame(fid):
            return np.zeros((0, 2)), np.zeros((0,))
        T = backend.pose_wc(fid)
        pids = np.concatenate([p for p, _ in self.obs[fid]])
        xy = np.concatenate([uv for _, uv in self.obs[fid]]).reshape(-1, 2)
        P = backend.points_w(pids)  # NaN where pending or left out by the backend
        P = (P - T[:3, 3]) @ T[:3, :3]
        keep = np.isfinite(P).all(axis=1) & (P[:, 2] > 0)
        return xy[keep], P[keep, 2]

    # --- after each backend update ------------------------------------------------------------------
    def after_update(self, backend, on_correction: CorrectionHandler | None = None) -> None:
        if not self.enabled or backend is None:
            return
        if self._backend is not None and backend is not self._backend:
            # the pipeline started a new map (tracking was lost): loops never join the two maps
            log.info("new backend map: loop detection starts afresh")
            self._done.clear()
            self.processed.clear()
            self.frozen_hosts.clear()
            self._archived += self.loops  # they belong to the finished map
            self.loops = []
            self.retired_links = []
            if self.classical is not None:
                self.classical.clear_database()
            if self.proximity is not None:
                self.proximity.clear()
        self._backend = backend
        ready = sorted(f for f in self.frozen_hosts if f not in self._done and backend.has_frame(f))
        for fid in ready:
            t0 = time.perf_counter()
            self._process_keyframe(backend, on_correction, fid)
            self.timings["keyframe"].append(time.perf_counter() - t0)

    def _process_keyframe(self, backend, on_correction: CorrectionHandler | None, fid: int) -> None:
        self._done.add(fid)
        if self.processed:  # frames between the last keyframe and this one were dropped by the frontend
            last = self.processed[-1]
            for det in (self.classical, self.proximity):
                if det is None:
                    continue
                for f in [f for f in det.observed() if last < f < fid]:
                    det.forget(f)
        self.processed.append(fid)
        self._since_loop += 1
        self._since_proximity += 1
        if self.classical is not None and fid in self.classical.bows:
            t0 = time.perf_counter()
            cands = self.classical.query(fid)
            self.timings["retrieval"].append(time.perf_counter() - t0)
            if self._since_loop > self.cfg.loop_cooldown and self.corrections_allowed:
                for cand in cands:  # best first; the first verified and plausible one closes the loop
                    if self._try_classical(backend, on_correction, cand.match, fid, cand.score) or \
                            self._since_loop <= self.cfg.loop_cooldown:  # or one conflicted: cooling down
                        break
        # a proximity round every `proximity_every` keyframes, and at once after a correction (the revisit
        # now reprojects with small flow)
        corrected = self._since_loop == 0
        periodic = self._since_proximity >= self.cfg.proximity_every
        if periodic:
            self._since_proximity = 0
            if not corrected:
                self._check_loops(backend)  # new data may show an accepted loop to be wrong
        if self.proximity is not None and (periodic or corrected):
            t0 = time.perf_counter()
            self.proximity.run(backend, self.processed, self.hosted)
            self.timings["proximity"].append(time.perf_counter() - t0)
            proposals = self.proximity.take_proposals()
            if proposals:
                t0 = time.perf_counter()
                self._link_to_retired(backend, on_correction, proposals)
                self.timings["retired_links"].append(time.perf_counter() - t0)

    def _try_classical(self, backend, on_correction: CorrectionHandler | None, old: int, new: int,
                       score: float) -> bool:
        t0 = time.perf_counter()
        v = self.classical.verify(old, new, lambda f: self.depth_samples(backend, f))
        self.timings["verification"].append(time.perf_counter() - t0)
        if v.constraint is None:
            log.debug("loop %d-%d rejected: %s", old, new, v.reason)
            self.rejected.append(dict(frame_i=old, frame_j=new, reason=v.reason, matches=v.matches,
                                      epipolar_inliers=v.epipolar_inliers, with_depth=v.with_depth))
            return False
        c = v.constraint
        why = self._implausible(backend, c)
        if why:
            log.info("loop %d-%d (%d inliers) rejected: %s", old, new, c.inliers, why)
            self.rejected.append(dict(frame_i=old, frame_j=new, reason=why, inliers=c.inliers))
            return False
        t0 = time.perf_counter()
        if self._agrees(backend, c):
            self._accept(backend, c, score)
            self.timings["agreeing_loop"].append(time.perf_counter() - t0)
            self.classical.reset_streak()
            self._since_loop = 1  # the cooldown runs, but no proximity round at once: nothing moved
            return True
        ok = self._correct(backend, on_correction, c, score)
        self.timings["correction"].append(time.perf_counter() - t0)
        if not ok:  # it conflicted with the kept loops: the next keyframes' candidates would too, each paying a
            self._since_loop = 1  # pose graph (tour: 224 such rejections); the cooldown applies
            return False
        self.classical.reset_streak()
        self._since_loop = 0
        return True

    # --- plausibility and consistency ---------------------------------------------------------------
    def _path_between(self, poses: dict[int, np.ndarray], a: int, b: int) -> float:
        fs = [f for f in sorted(poses) if a <= f <= b]
        c = np.array([poses[f][:3, 3] for f in fs])
        return float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()) if len(c) > 1 else 0.0

    def _disagreement(self, T_i: np.ndarray, T_j: np.ndarray, c: LoopConstraint) -> tuple[float, float]:
        """Translation (map units, in frame i) and rotation (deg) between the estimate and the constraint."""
        rel = np.linalg.inv(T_i) @ T_j
        return (float(np.linalg.norm(rel[:3, 3] - c.translation)),
                rotation_angle_deg(rel[:3, :3].T @ c.rotation))

    def _allowed(self, path: float) -> tuple[float, float]:
        return self.cfg.max_drift_fraction * path, self.cfg.max_drift_deg

    def _implausible(self, backend, c: LoopConstraint) -> str:
        """Why the correction this loop implies exceeds what the distance travelled lets drift, or ''."""
        frames = backend.frame_ids()
        poses = backend.poses_wc([f for f in frames if c.frame_i <= f <= c.frame_j])
        path = self._path_between(poses, c.frame_i, c.frame_j)
        dt, dr = self._disagreement(poses[c.frame_i], poses[c.frame_j], c)
        max_t, max_r = self._allowed(path)
        if not (np.isfinite(c.scale) and abs(math.log(c.scale)) <= math.log(self.cfg.max_scale_drift)):
            return f"scale change {c.scale:.3f} beyond {self.cfg.max_scale_drift}"
        if dt > max_t:
            return f"translation disagreement {dt:.2f} > {max_t:.2f} (drift allowed over {path:.1f} of path)"
        if dr > max_r:
            return f"rotation disagreement {dr:.1f} deg > {max_r:.1f} deg"
        return ""

    def _agrees(self, backend, c: LoopConstraint) -> bool:
        """Whether the map already agrees with the loop to within `loop.correct_min_steps` keyframe steps
        (the median distance between consecutive keyframes from frame i to frame j: scale-free, unlike map
        units), `loop.correct_min_deg` degrees and a Sim(3) scale within `loop.correct_min_scale`. Such a
        loop needs no pose graph and no re-seed of the whole map: its constraint in iSAM2 (a prior on the
        new frame where the old one is retired) absorbs it. A revisit closes a loop every few keyframes,
        and after the first correction most agree."""
        if self.cfg.correct_min_steps <= 0 or not any(l.corrected and not l.removed for l in self.loops):
            return False  # the map's first loop always corrects it: a drive's drift can be within the bounds
        if not backend.is_retired(c.frame_i):  # in iSAM2 both ends are refined, and a re-seed also applies
            return False  # the loop's scale (150-frame drive: 0.79 m against 0.10 m without loops, if not)
        if c.measures_scale and abs(math.log(c.scale)) > math.log(self.cfg.correct_min_scale):
            return False
        poses = backend.poses_wc([f for f in backend.frame_ids() if c.frame_i <= f <= c.frame_j])
        return self._agrees_in(poses, c)

    def _agrees_in(self, poses: dict[int, np.ndarray], c: LoopConstraint) -> bool:
        dt, dr = self._disagreement(poses[c.frame_i], poses[c.frame_j], c)
        return dt <= self.cfg.correct_min_steps * self._keyframe_step(poses) and dr <= self.cfg.correct_min_deg

    @staticmethod
    def _keyframe_step(poses: dict[int, np.ndarray]) -> float:
        centres = np.array([poses[f][:3, 3] for f in sorted(poses)])
        if len(centres) < 2:
            return 0.0
        return float(np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1)))

    def _accept(self, backend, c: LoopConstraint, score: float) -> None:
        """A loop the map agrees with: its robust pose constraint alone; it joins later pose graphs."""
        # its scale was not applied (iSAM2's constraint is SE(3)), and agreeing scales are within the Sim(3)
        # estimate's noise: later pose graphs leave it free, as for PnP edges, so it cannot conflict on scale
        c = dataclasses.replace(self._stamped(backend, c), measures_scale=False)
        loop = AcceptedLoop(c, score, 0.0, 0.0, corrected=False)
        loop.factor_ids = list(backend.add_pose_constraints([self._loop_factor(c)]))
        self.loops.append(loop)
        log.info("loop accepted %d-%d (%s, %d inliers, score %.3f): agrees with the map, no correction",
                 c.frame_i, c.frame_j, c.source, c.inliers, score)

    # --- correction ---------------------------------------------------------------------------------
    def _correct(self, backend, on_correction: CorrectionHandler | None, c: LoopConstraint, score: float) -> bool:
        """Pose graph over every kept loop and the new one; re-seed the backend with its solution.

        Loops must agree with one another: after solving, a loop whose whitened residual exceeds
        LOOP_RESIDUAL_MAX conflicts. The side with fewer inliers loses: the new loop is rejected (nothing
        changes), or the older conflicting loops are removed from the backend by factor index and the graph
        is solved again without them. Returns whether the new loop was applied.
        """
        t0 = time.perf_counter()
        c = self._stamped(backend, c)
        poses = backend.poses_wc(backend.frame_ids())  # the poses only: the map's points are not needed
        measured = backend.pose_graph_edges()  # the retired map's own relative poses, if frames retired
        live = [l for l in self.loops if not l.removed]
        result = self.solve_pose_graph(poses, self._kept(backend, live) + [c], measured=measured)
        bad = [l for l, r in zip(live, result.loop_residuals[:len(live)]) if r > LOOP_RESIDUAL_MAX]
        if result.loop_residuals[-1] > LOOP_RESIDUAL_MAX or bad:
            bad = bad or live  # the new loop cannot be satisfied together with the kept ones
            if any(l.constraint.inliers >= c.inliers for l in bad):
                log.info("loop %d-%d (%d inliers) rejected: conflicts with the loops kept (residual %.1f)",
                         c.frame_i, c.frame_j, c.inliers, result.loop_residuals[-1])
                self.rejected.append(dict(frame_i=c.frame_i, frame_j=c.frame_j, inliers=c.inliers,
                                          reason="conflicts with kept loops"))
                self.timings["pose_graph"].append(time.perf_counter() - t0)
                return False
            for l in bad:
                self._remove(backend, l, f"conflicts with the better loop {c.frame_i}-{c.frame_j}")
            live = [l for l in self.loops if not l.removed]
            result = self.solve_pose_graph(poses, self._kept(backend, live) + [c], measured=measured)
        self.timings["pose_graph"].append(time.perf_counter() - t0)
        T_new = result.poses_wc[c.frame_j]
        moved = float(np.linalg.norm(T_new[:3, 3] - poses[c.frame_j][:3, 3]))
        turned = rotation_angle_deg(T_new[:3, :3].T @ poses[c.frame_j][:3, :3])
        t0 = time.perf_counter()
        loop = AcceptedLoop(c, score, moved, turned)
        # the loop's constraint goes in with the re-seed's rebuild: an update after it would re-eliminate
        # the whole loop once more
        loop.factor_ids = list(backend.reseed(result.poses_wc, result.scales, [self._loop_factor(c)]))
        self.timings["reseed"].append(time.perf_counter() - t0)
        self.loops.append(loop)
        log.info("loop closed %d-%d (%s, %d inliers, score %.3f): frame %d moved %.2f, turned %.2f deg; "
                 "pose graph error %.1f -> %.1f", c.frame_i, c.frame_j, c.source, c.inliers, score, c.frame_j,
                 moved, turned, result.error_before, result.error_after)
        if on_correction is not None:
            on_correction(poses, backend.poses_wc(sorted(poses)))
        self._check_loops(backend)
        return True

    def _link_to_retired(self, backend, on_correction: CorrectionHandler | None, proposals: list) -> None:
        """Proximity pairs whose old frame is retired (out of iSAM2, moved only by the pose graph). A prior
        on the new frame alone would bend the active region onto the old map and leave the old map as it
        is; so when the pairs disagree with the map beyond what a prior absorbs, they join the Sim(3) pose
        graph as loop edges (scale left free: PnP does not measure it) and the map is corrected as for a
        classical loop. Every such pair stays in later pose graphs, where it keeps the old map in place."""
        proposals = [(self._stamped(backend, c), rel, flow) for c, rel, flow in proposals]
        poses = backend.poses_wc(sorted({f for c, _, _ in proposals for f in (c.frame_i, c.frame_j)}))
        keep = []
        for c, rel, flow in proposals:
            why = self._implausible(backend, c)
            if why:
                log.info("proximity %d-%d rejected: %s", c.frame_i, c.frame_j, why)
                self.rejected.append(dict(frame_i=c.frame_i, frame_j=c.frame_j, reason="proximity: " + why,
                                          inliers=c.inliers))
                continue
            keep.append((c, rel, flow))
        if not keep:
            return
        worst = max(self._disagreement(poses[c.frame_i], poses[c.frame_j], c)[0] for c, _, _ in keep)
        factors = [(c.frame_i, c.frame_j, rel.T_ij, rel.covariance, True) for c, rel, _ in keep]
        span = backend.poses_wc([f for f in backend.frame_ids()
                                 if min(c.frame_i for c, _, _ in keep) <= f <= max(c.frame_j for c, _, _ in keep)])
        agree = self.cfg.correct_min_steps > 0 and all(self._agrees_in(span, c) for c, _, _ in keep)
        if agree or not self.corrections_allowed:
            ids = backend.add_pose_constraints(factors)  # priors on the new frames: the map agrees already
        else:
            t0 = time.perf_counter()
            frames = backend.frame_ids()
            before = backend.poses_wc(frames)
            live = [l for l in self.loops if not l.removed]
            result = self.solve_pose_graph(before, self._kept(backend, live) + [c for c, _, _ in keep],
                                           measured=backend.pose_graph_edges())
            self.timings["pose_graph"].append(time.perf_counter() - t0)
            ids = backend.reseed(result.poses_wc, result.scales, factors)
            log.info("proximity to retired frames corrected the map: %s (largest disagreement %.2f)",
                     ", ".join(f"{c.frame_i}-{c.frame_j}" for c, _, _ in keep), worst)
            if on_correction is not None:
                on_correction(before, backend.poses_wc(frames))
        for (c, rel, flow), fid in zip(keep, ids):
            self.retired_links.append(c)
            self.proximity.record_link(c, flow, [fid])

    def _stamped(self, backend, c: LoopConstraint) -> LoopConstraint:
        """The constraint with the map's units at measurement (see LoopConstraint.scale_i)."""
        s = backend.frame_scales([c.frame_i, c.frame_j])
        return dataclasses.replace(c, scale_i=s[c.frame_i], scale_j=s[c.frame_j])

    def _kept(self, backend, live: list[AcceptedLoop]) -> list[LoopConstraint]:
        """The kept loops (in `live` order) and the proximity links to retired frames, in today's units."""
        cs = [l.constraint for l in live] + self.retired_links
        scales = backend.frame_scales({f for c in cs for f in (c.frame_i, c.frame_j)})
        return [in_current_units(c, scales) for c in cs]

    def _remove(self, backend, loop: AcceptedLoop, why: str) -> None:
        c = loop.constraint
        log.warning("loop %d-%d removed: %s", c.frame_i, c.frame_j, why)
        if loop.factor_ids:
            backend.remove_factors(loop.factor_ids)
        loop.removed = True

    def _loop_factor(self, c: LoopConstraint) -> tuple:
        """The loop's robust pose constraint in the backend (frame_i, frame_j, T_ij, sigmas, robust)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = c.rotation, c.translation
        ts = max(LOOP_TRANS_SIGMA_MIN, LOOP_TRANS_SIGMA_FRACTION * float(np.linalg.norm(c.translation)))
        return (c.frame_i, c.frame_j, T, (LOOP_ROT_SIGMA, ts), True)

    def _check_loops(self, backend) -> None:
        """Remove (by factor index) every kept loop the corrected map now contradicts."""
        live = [l for l in self.loops if not l.removed]
        if not live:
            return
        frames = backend.frame_ids()
        poses = backend.poses_wc(frames)
        for l, c in zip(live, self._kept(backend, live)):
            dt, dr = self._disagreement(poses[c.frame_i], poses[c.frame_j], c)
            max_t, max_r = self._allowed(self._path_between(poses, c.frame_i, c.frame_j))
            if dt > INCONSISTENT_FACTOR * max_t or dr > INCONSISTENT_FACTOR * max_r:
                self._remove(backend, l, f"contradicts the map ({dt:.2f}, {dr:.1f} deg)")

    # --- outputs ------------------------------------------------------------------------------------
    def summary(self, metres_per_unit: float | None = None) -> list[dict[str, Any]]:
        """Accepted loops (classical, then proximity links) for metrics.json; `metres_per_unit` converts the
        correction size to metres when ground truth gave the map's scale."""
        loops = self._archived + self.loops
        return [l.as_dict(metres_per_unit) for l in loops] + (self.proximity.summary() if self.proximity else [])

    def _rejection_counts(self) -> dict[str, int]:
        """Rejected candidates by reason (numbers stripped, so that alike reasons count together)."""
        counts: dict[str, int] = defaultdict(int)
        for r in self.rejected:
            reason = str(r.get("reason", "?"))
            counts[re.sub(r"\(.*?\)|[-+]?\d[\d.]*", "#", reason).split(" > ")[0].strip()] += 1
        return dict(sorted(counts.items(), key=lambda kv: -kv[1]))

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {"keyframes_processed": len(self.processed), "rejected": len(self.rejected),
                               "accepted": sum(not l.removed for l in self.loops),
                               "removed": sum(l.removed for l in self.loops),
                               "rejected_by": self._rejection_counts()}
        for k, v in self.timings.items():
            a = np.asarray(v)
            out[f"{k}_ms_mean"] = float(a.mean() * 1e3)
            out[f"{k}_ms_max"] = float(a.max() * 1e3)
            out[f"{k}_calls"] = int(a.size)
        return out
