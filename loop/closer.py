"""The loop closer: it runs the loop detectors on each keyframe whose structure has reached the map, judges
what they propose, and asks the map service for the writes (loop/interfaces.py: the contract).

Flow (in the map worker process with the backend, dinovo_slam/map_process.py; costs in
benchmarks/loop_closure.py):
1. `observe_frame(frame)` / `observe_gray`: every tracked frame goes to every detector (ORB + TF-IDF vector,
   the grey image for proximity); keyframe status is only known later.
2. `after_update(view, writer)`: after each batch, keyframes whose own patches are now in the map are
   processed in order; each detector proposes (`LoopDetector.propose`) and the closer decides:
   - a `LoopProposal` (classical: retrieval -> temporal consistency -> verification) -> plausibility -> (a
     loop the map already agrees with, `loop.correct_min_steps`: its pose constraint only) -> Sim(3) pose
     graph -> `writer.correct` (re-seed) with the loop's robust pose constraint; while
     `corrections_allowed` is False (the last correction has not reached the frontend) or during the
     cooldown, loop proposals are not asked for;
   - `ObservationProposal` / `ConstraintProposal` (proximity between frames in the optimisation): inserted;
   - `RetiredLinkProposal`s (proximity to retired frames): priors, or a pose-graph correction together.
   Loops whose constraint later disagrees with the map are removed by factor index.

The closer reads the map through a `MapView` and writes through a `MapWriter` only (no import of the
backend or of a frontend); the Sim(3) pose-graph solver is handed in by the pipeline.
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
from dinovo_slam.types import Frame, LoopConstraint

from .interfaces import (ConstraintProposal, DetectionContext, LoopDetector, LoopProposal, MapView, MapWriter,
                         ObservationProposal, Rejection, RetiredLinkProposal)
from .vocabulary import to_gray

log = logging.getLogger("dinovo_slam.loop")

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


class PathLengths:
    """Distance travelled between any two frames of a pose dict (camera centres in frame order), from one
    cumulative sum: each query is two binary searches."""

    def __init__(self, poses: dict[int, np.ndarray]) -> None:
        self.frames = np.array(sorted(poses), dtype=np.int64)
        centres = np.array([poses[f][:3, 3] for f in self.frames.tolist()], dtype=np.float64).reshape(-1, 3)
        steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        self.cumulative = np.concatenate([[0.0], np.cumsum(steps)])

    def between(self, a: int, b: int) -> float:
        """Path over the frames f with a <= f <= b (0 for fewer than two)."""
        lo = int(np.searchsorted(self.frames, a, side="left"))
        hi = int(np.searchsorted(self.frames, b, side="right")) - 1
        return float(self.cumulative[hi] - self.cumulative[lo]) if hi > lo else 0.0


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
    # how far the map was from the loop when it was judged: keyframe steps, degrees, the loop's scale and
    # whether frame i had retired (what `_agrees` tests; a corrected loop failed one of them)
    disagreement: dict[str, Any] = field(default_factory=dict)

    def as_dict(self, metres_per_unit: float | None = None) -> dict[str, Any]:
        c = self.constraint
        out = dict(frame_i=c.frame_i, frame_j=c.frame_j, inliers=c.inliers, source=c.source,
                   score=round(self.score, 4), scale=round(float(c.scale), 5),
                   correction_map_units=round(self.correction_map, 4), correction_deg=round(self.correction_deg, 3),
                   corrected=self.corrected, removed=self.removed,
                   # inf (no keyframe step to measure in) is not JSON: written as null
                   **{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                      for k, v in self.disagreement.items()},
                   # the measurement itself, T_i^-1 T_j in frame i's units when it was made: a benchmark
                   # judges it against ground truth (benchmarks/long_run.py)
                   rotation=np.round(np.asarray(c.rotation, float), 6).tolist(),
                   translation=np.round(np.asarray(c.translation, float), 5).tolist())
        if metres_per_unit is not None:  # known with ground truth (the Sim(3) alignment's scale)
            out["correction_m"] = round(self.correction_map * metres_per_unit, 4)
        return out


class LoopCloser:
    def __init__(self, cfg: LoopConfig, solve_pose_graph: Callable | None,
                 detectors: list[LoopDetector] | None = None) -> None:
        self.cfg = cfg
        self.solve_pose_graph = solve_pose_graph
        self.detectors: list[LoopDetector] = list(detectors or [])
        self.processed: list[int] = []
        self._waiting: set[int] = set()  # keyframes whose patches were added, not yet in the backend's graph
        self._hosts_seen = 0  # how many of the map's host frames the closer has taken (MapView.host_frames)
        self._archived: list[AcceptedLoop] = []
        self.loops: list[AcceptedLoop] = []
        self.retired_links: list[LoopConstraint] = []  # proximity pairs to retired frames: pose-graph edges
        self.rejected: list[dict[str, Any]] = []
        self.timings: dict[str, list[float]] = defaultdict(list)
        self.pose_graph_work: list[tuple[int, int, int]] = []  # per solve: nodes, iterations, loop edges
        self._since_loop = 10**9
        self._since_check = 0
        self.corrections_allowed = True  # False while the last correction has not reached the frontend

    @property
    def enabled(self) -> bool:
        return bool(self.detectors)

    # --- inputs ---------------------------------------------------------------------------------------
    def observe_frame(self, frame: Frame) -> None:
        if self.enabled:
            self.observe_gray(frame.index, to_gray(frame.image))

    def observe_gray(self, index: int, gray: np.ndarray) -> None:
        """`observe_frame` for a frame already converted to grey (what the map worker process is sent)."""
        if not self.enabled:
            return
        t0 = time.perf_counter()
        for det in self.detectors:
            det.observe(int(index), gray)
        self.timings["observe"].append(time.perf_counter() - t0)

    def new_map(self) -> None:
        """The map service started a new map segment (tracking was lost): loops never join the two maps."""
        log.info("new backend map: loop detection starts afresh")
        self._waiting.clear()
        self.processed.clear()
        self._archived += self.loops  # they belong to the finished map
        self.loops = []
        self.retired_links = []
        for det in self.detectors:
            det.clear()

    # --- after each backend update ------------------------------------------------------------------
    def after_update(self, view: MapView, writer: MapWriter) -> None:
        if not self.enabled:
            return
        hosts = view.host_frames(self._hosts_seen)
        self._hosts_seen += len(hosts)
        self._waiting.update(hosts)  # the store names each host once
        ready = sorted(f for f in self._waiting if view.has_frame(f))
        for fid in ready:
            self._waiting.discard(fid)
            t0 = time.perf_counter()
            self._process_keyframe(view, writer, fid)
            self.timings["keyframe"].append(time.perf_counter() - t0)

    def _process_keyframe(self, view: MapView, writer: MapWriter, fid: int) -> None:
        if self.processed:  # frames between the last keyframe and this one were dropped by the frontend
            last = self.processed[-1]
            for det in self.detectors:
                for f in [f for f in det.observed() if last < f < fid]:
                    det.forget(f)
        self.processed.append(fid)
        self._since_loop += 1
        self._since_check += 1
        # every `proximity_every` keyframes, kept loops are checked against the map (new data may show one
        # to be wrong), unless the map was corrected at this keyframe (the correction checked them)
        periodic = self._since_check >= self.cfg.proximity_every
        if periodic:
            self._since_check = 0
        for det in self.detectors:
            ctx = DetectionContext(self.processed, corrected=self._since_loop == 0,
                                   loops_allowed=self._since_loop > self.cfg.loop_cooldown and self.corrections_allowed)
            t0 = time.perf_counter()
            retired: list[RetiredLinkProposal] = []
            for proposal in det.propose(view, fid, ctx):
                if isinstance(proposal, Rejection):
                    self.rejected.append(proposal.info)
                elif isinstance(proposal, LoopProposal):
                    if not ctx.loops_allowed:
                        break
                    # best first: the first verified and plausible one closes the loop; a conflict starts
                    # the cooldown
                    if self._try_loop(view, writer, det, proposal) or self._since_loop <= self.cfg.loop_cooldown:
                        break
                elif isinstance(proposal, RetiredLinkProposal):
                    retired.append(proposal)
                else:
                    self._insert(writer, det, proposal)
            self.timings[det.name].append(time.perf_counter() - t0)  # per keyframe: proposing and inserting
            if retired:
                t0 = time.perf_counter()
                self._link_to_retired(view, writer, det, retired)
                self.timings["retired_links"].append(time.perf_counter() - t0)
        if periodic and self._since_loop != 0:
            self._check_loops(view, writer)

    def _insert(self, writer: MapWriter, det: LoopDetector,
                proposal: ObservationProposal | ConstraintProposal) -> None:
        """Proposed edges or pose constraints between frames still in the optimisation, as proposed."""
        try:
            if isinstance(proposal, ObservationProposal):
                ids = writer.add_observations(proposal.batch)
            else:
                ids = writer.add_pose_constraints(proposal.constraints)
        except ValueError as exc:  # the backend validates what it is given and changes nothing
            log.warning("%s: proposal not inserted: %s", det.name, exc)
            return
        det.accepted(proposal, list(ids))

    def _try_loop(self, view: MapView, writer: MapWriter, det: LoopDetector, proposal: LoopProposal) -> bool:
        c, score = proposal.constraint, proposal.score
        why = self._implausible(view, c)
        if why:
            log.info("loop %d-%d (%d inliers) rejected: %s", c.frame_i, c.frame_j, c.inliers, why)
            self.rejected.append(dict(frame_i=c.frame_i, frame_j=c.frame_j, reason=why, inliers=c.inliers))
            return False
        t0 = time.perf_counter()
        measure = self._measure(view, c)
        if self._agrees(view, c, measure):
            self._accept(view, writer, c, score)
            self.loops[-1].disagreement = measure
            self.timings["agreeing_loop"].append(time.perf_counter() - t0)
            det.accepted(proposal, self.loops[-1].factor_ids)
            self._since_loop = 1  # the cooldown runs, but no proximity round at once: nothing moved
            return True
        ok = self._correct(view, writer, c, score)
        self.timings["correction"].append(time.perf_counter() - t0)
        if not ok:  # it conflicted with the kept loops: the next keyframes' candidates would too, each paying a
            self._since_loop = 1  # pose graph (tour: 224 such rejections); the cooldown applies
            return False
        self.loops[-1].disagreement = measure
        det.accepted(proposal, self.loops[-1].factor_ids)
        self._since_loop = 0
        return True

    @staticmethod
    def _path_between(poses: dict[int, np.ndarray], a: int, b: int) -> float:
        return PathLengths(poses).between(a, b)

    def _disagreement(self, T_i: np.ndarray, T_j: np.ndarray, c: LoopConstraint) -> tuple[float, float]:
        """Translation (map units, in frame i) and rotation (deg) between the estimate and the constraint."""
        rel = np.linalg.inv(T_i) @ T_j
        return (float(np.linalg.norm(rel[:3, 3] - c.translation)),
                rotation_angle_deg(rel[:3, :3].T @ c.rotation))

    def _allowed(self, path: float) -> tuple[float, float]:
        return self.cfg.max_drift_fraction * path, self.cfg.max_drift_deg

    def _implausible(self, view: MapView, c: LoopConstraint) -> str:
        """Why the correction this loop implies exceeds what the distance travelled lets drift, or ''."""
        frames = view.frame_ids()
        poses = view.poses_wc([f for f in frames if c.frame_i <= f <= c.frame_j])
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

    def _measure(self, view: MapView, c: LoopConstraint) -> dict[str, Any]:
        """How far the map is from the loop: translation in keyframe steps (the median distance between
        consecutive keyframes from frame i to frame j: scale-free, unlike map units), rotation in degrees,
        the loop's Sim(3) scale and whether frame i has left iSAM2."""
        poses = view.poses_wc([f for f in view.frame_ids() if c.frame_i <= f <= c.frame_j])
        dt, dr = self._disagreement(poses[c.frame_i], poses[c.frame_j], c)
        step = self._keyframe_step(poses)
        return dict(disagreement_steps=round(dt / step, 3) if step > 0 else float("inf"),
                    disagreement_deg=round(dr, 3), frame_i_retired=bool(view.is_retired(c.frame_i)))

    def _agrees(self, view: MapView, c: LoopConstraint, measure: dict[str, Any] | None = None) -> bool:
        """Whether the map already agrees with the loop to within `loop.correct_min_steps` keyframe steps,
        `loop.correct_min_deg` degrees and a Sim(3) scale within `loop.correct_min_scale` (`_measure`). Such a
        loop needs no pose graph and no re-seed of the whole map: its constraint in iSAM2 (a prior on the
        new frame where the old one is retired) absorbs it. A revisit closes a loop every few keyframes,
        and after the first correction most agree."""
        if self.cfg.correct_min_steps <= 0 or not any(l.corrected and not l.removed for l in self.loops):
            return False  # the map's first loop always corrects it: a drive's drift can be within the bounds
        m = measure or self._measure(view, c)
        if not m["frame_i_retired"]:  # in iSAM2 both ends are refined, and a re-seed also applies the loop's
            return False  # scale (150-frame drive: 0.79 m against 0.10 m without loops, if not)
        if c.measures_scale and abs(math.log(c.scale)) > math.log(self.cfg.correct_min_scale):
            return False
        return (m["disagreement_steps"] <= self.cfg.correct_min_steps
                and m["disagreement_deg"] <= self.cfg.correct_min_deg)

    def _agrees_in(self, poses: dict[int, np.ndarray], c: LoopConstraint) -> bool:
        dt, dr = self._disagreement(poses[c.frame_i], poses[c.frame_j], c)
        return dt <= self.cfg.correct_min_steps * self._keyframe_step(poses) and dr <= self.cfg.correct_min_deg

    @staticmethod
    def _keyframe_step(poses: dict[int, np.ndarray]) -> float:
        centres = np.array([poses[f][:3, 3] for f in sorted(poses)])
        if len(centres) < 2:
            return 0.0
        return float(np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1)))

    def _accept(self, view: MapView, writer: MapWriter, c: LoopConstraint, score: float) -> None:
        """A loop the map agrees with: its robust pose constraint alone; it joins later pose graphs."""
        # its scale was not applied (iSAM2's constraint is SE(3)), and agreeing scales are within the Sim(3)
        # estimate's noise: later pose graphs leave it free, as for PnP edges, so it cannot conflict on scale
        c = dataclasses.replace(self._stamped(view, c), measures_scale=False)
        loop = AcceptedLoop(c, score, 0.0, 0.0, corrected=False)
        loop.factor_ids = list(writer.add_pose_constraints([self._loop_factor(c)]))
        self.loops.append(loop)
        log.info("loop accepted %d-%d (%s, %d inliers, score %.3f): agrees with the map, no correction",
                 c.frame_i, c.frame_j, c.source, c.inliers, score)

    # --- correction ---------------------------------------------------------------------------------
    def _correct(self, view: MapView, writer: MapWriter, c: LoopConstraint, score: float) -> bool:
        """Pose graph over every kept loop and the new one; re-seed the backend with its solution.

        Loops must agree with one another: after solving, a loop whose whitened residual exceeds
        LOOP_RESIDUAL_MAX conflicts. The side with fewer inliers loses: the new loop is rejected (nothing
        changes), or the older conflicting loops are removed from the backend by factor index and the graph
        is solved again without them. Returns whether the new loop was applied.
        """
        t0 = time.perf_counter()
        c = self._stamped(view, c)
        poses = view.poses_wc(view.frame_ids())  # the poses only: the map's points are not needed
        measured = view.pose_graph_edges()  # the retired map's own relative poses, if frames retired
        live = [l for l in self.loops if not l.removed]
        result = self._solve(poses, self._kept(view, live) + [c], measured=measured)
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
                self._remove(writer, l, f"conflicts with the better loop {c.frame_i}-{c.frame_j}")
            live = [l for l in self.loops if not l.removed]
            result = self._solve(poses, self._kept(view, live) + [c], measured=measured)
        self.timings["pose_graph"].append(time.perf_counter() - t0)
        T_new = result.poses_wc[c.frame_j]
        moved = float(np.linalg.norm(T_new[:3, 3] - poses[c.frame_j][:3, 3]))
        turned = rotation_angle_deg(T_new[:3, :3].T @ poses[c.frame_j][:3, :3])
        t0 = time.perf_counter()
        loop = AcceptedLoop(c, score, moved, turned)
        # the loop's constraint goes in with the re-seed's rebuild: an update after it would re-eliminate
        # the whole loop once more
        loop.factor_ids = list(writer.correct(result.poses_wc, result.scales, [self._loop_factor(c)]))
        self.timings["reseed"].append(time.perf_counter() - t0)
        self.loops.append(loop)
        log.info("loop closed %d-%d (%s, %d inliers, score %.3f): frame %d moved %.2f, turned %.2f deg; "
                 "pose graph error %.1f -> %.1f", c.frame_i, c.frame_j, c.source, c.inliers, score, c.frame_j,
                 moved, turned, result.error_before, result.error_after)
        self._check_loops(view, writer)
        return True

    def _solve(self, poses: dict[int, np.ndarray], loops: list[LoopConstraint], **kw: Any):
        """The pose-graph solver, its size and iterations counted (stats: pose_graph_nodes_*, _iterations_*)."""
        result = self.solve_pose_graph(poses, loops, **kw)
        self.pose_graph_work.append((int(getattr(result, "nodes", 0)), int(getattr(result, "iterations", 0)),
                                     len(loops)))
        return result

    def _link_to_retired(self, view: MapView, writer: MapWriter, det: LoopDetector,
                         proposals: list[RetiredLinkProposal]) -> None:
        """Proximity pairs whose old frame is retired (out of iSAM2, moved only by the pose graph). A prior
        on the new frame alone would bend the active region onto the old map and leave the old map as it
        is; so when the pairs disagree with the map beyond what a prior absorbs, they join the Sim(3) pose
        graph as loop edges (scale left free: PnP does not measure it) and the map is corrected as for a
        classical loop. Every such pair stays in later pose graphs, where it keeps the old map in place."""
        stamped = [(self._stamped(view, p.constraint), p) for p in proposals]
        poses = view.poses_wc(sorted({f for c, _ in stamped for f in (c.frame_i, c.frame_j)}))
        keep: list[tuple[LoopConstraint, RetiredLinkProposal]] = []
        for c, p in stamped:
            why = self._implausible(view, c)
            if why:
                log.info("proximity %d-%d rejected: %s", c.frame_i, c.frame_j, why)
                self.rejected.append(dict(frame_i=c.frame_i, frame_j=c.frame_j, reason="proximity: " + why,
                                          inliers=c.inliers))
                continue
            keep.append((c, p))
        if not keep:
            return
        worst = max(self._disagreement(poses[c.frame_i], poses[c.frame_j], c)[0] for c, _ in keep)
        factors = [(c.frame_i, c.frame_j, p.T_ij, p.covariance, True) for c, p in keep]
        lo, hi = min(c.frame_i for c, _ in keep), max(c.frame_j for c, _ in keep)
        span = view.poses_wc([f for f in view.frame_ids() if lo <= f <= hi])
        agree = self.cfg.correct_min_steps > 0 and all(self._agrees_in(span, c) for c, _ in keep)
        if agree or not self.corrections_allowed:
            ids = writer.add_pose_constraints(factors)  # priors on the new frames: the map agrees already
        else:
            t0 = time.perf_counter()
            before = view.poses_wc(view.frame_ids())
            live = [l for l in self.loops if not l.removed]
            result = self._solve(before, self._kept(view, live) + [c for c, _ in keep],
                                 measured=view.pose_graph_edges())
            self.timings["pose_graph"].append(time.perf_counter() - t0)
            ids = writer.correct(result.poses_wc, result.scales, factors)
            log.info("proximity to retired frames corrected the map: %s (largest disagreement %.2f)",
                     ", ".join(f"{c.frame_i}-{c.frame_j}" for c, _ in keep), worst)
        for (c, p), fid in zip(keep, ids):
            self.retired_links.append(c)
            det.accepted(dataclasses.replace(p, constraint=c), [fid])

    def _stamped(self, view: MapView, c: LoopConstraint) -> LoopConstraint:
        """The constraint with the map's units at measurement (see LoopConstraint.scale_i)."""
        s = view.frame_scales([c.frame_i, c.frame_j])
        return dataclasses.replace(c, scale_i=s[c.frame_i], scale_j=s[c.frame_j])

    def _kept(self, view: MapView, live: list[AcceptedLoop]) -> list[LoopConstraint]:
        """The kept loops (in `live` order) and the proximity links to retired frames, in today's units."""
        cs = [l.constraint for l in live] + self.retired_links
        scales = view.frame_scales({f for c in cs for f in (c.frame_i, c.frame_j)})
        return [in_current_units(c, scales) for c in cs]

    def _remove(self, writer: MapWriter, loop: AcceptedLoop, why: str) -> None:
        c = loop.constraint
        log.warning("loop %d-%d removed: %s", c.frame_i, c.frame_j, why)
        if loop.factor_ids:
            writer.remove_factors(loop.factor_ids)
        loop.removed = True

    def _loop_factor(self, c: LoopConstraint) -> tuple:
        """The loop's robust pose constraint in the backend (frame_i, frame_j, T_ij, sigmas, robust)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = c.rotation, c.translation
        ts = max(LOOP_TRANS_SIGMA_MIN, LOOP_TRANS_SIGMA_FRACTION * float(np.linalg.norm(c.translation)))
        return (c.frame_i, c.frame_j, T, (LOOP_ROT_SIGMA, ts), True)

    def _check_loops(self, view: MapView, writer: MapWriter) -> None:
        """Remove (by factor index) every kept loop the corrected map now contradicts."""
        live = [l for l in self.loops if not l.removed]
        if not live:
            return
        frames = view.frame_ids()
        poses = view.poses_wc(frames)
        paths = PathLengths(poses)  # once: a loop over every frame per kept loop took 39 s of the tour
        for l, c in zip(live, self._kept(view, live)):
            dt, dr = self._disagreement(poses[c.frame_i], poses[c.frame_j], c)
            max_t, max_r = self._allowed(paths.between(c.frame_i, c.frame_j))
            if dt > INCONSISTENT_FACTOR * max_t or dr > INCONSISTENT_FACTOR * max_r:
                self._remove(writer, l, f"contradicts the map ({dt:.2f}, {dr:.1f} deg)")

    # --- outputs ------------------------------------------------------------------------------------
    def summary(self, metres_per_unit: float | None = None) -> list[dict[str, Any]]:
        """Accepted loops (classical, then proximity links) for metrics.json; `metres_per_unit` converts the
        correction size to metres when ground truth gave the map's scale."""
        loops = self._archived + self.loops
        return [l.as_dict(metres_per_unit) for l in loops] + [d for det in self.detectors for d in det.summary()]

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
        if self.pose_graph_work:
            work = np.asarray(self.pose_graph_work, dtype=float)
            for k, name in enumerate(("nodes", "iterations", "loop_edges")):
                out[f"pose_graph_{name}_mean"] = float(work[:, k].mean())
                out[f"pose_graph_{name}_max"] = int(work[:, k].max())
        timings = dict(self.timings)
        for det in self.detectors:  # their own steps (retrieval, verification, ...)
            timings.update({k: v for k, v in det.timings.items() if v})
        for k, v in timings.items():
            if not len(v):
                continue
            a = np.asarray(v)
            out[f"{k}_ms_mean"] = float(a.mean() * 1e3)
            out[f"{k}_ms_max"] = float(a.max() * 1e3)
            out[f"{k}_calls"] = int(a.size)
        return out
