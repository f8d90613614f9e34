"""Proximity loop closure (DPV-SLAM): old patches re-projected into recent keyframes with the backend's
estimate; frame pairs where they barely move (mean flow < `proximity_flow_thresh` px) and that are at least
`min_separation` frames apart and that revisit a place (camera distance < REVISIT_RATIO x the path
between them, so that the view ahead on a straight road does not count) get edges measured by the frontend's flow estimator. With `proximity_constraint: pose` each pair becomes
one pose-to-pose factor: the old frame's map points at the measured pixels give the relative pose by PnP,
with its covariance (loop/relative_pose.py). The default, `reprojection`, inserts the edges themselves
(DPV-SLAM's way) as one batch of reprojection factors on existing landmarks: observations of old landmarks are the
expensive kind of iSAM2 update (REFERENCE.md), so one round inserts at most `proximity_max_edges` edges over
at most `proximity_max_pairs` pairs.
"""
from __future__ import annotations

import logging
import time
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from dinovo_slam.config import LoopConfig
from dinovo_slam.types import FactorBatch, FlowEstimator, Intrinsics, LoopConstraint

from .interfaces import (ConstraintProposal, DetectionContext, MapView, ObservationProposal, Proposal,
                         RetiredLinkProposal)
from .relative_pose import relative_pose

log = logging.getLogger("dinovo_slam.loop")

MIN_VISIBLE = 8  # an old keyframe's patches visible in the recent one, for its mean flow to count
MIN_EDGES_PER_PAIR = 8  # a pair whose flow estimator finds fewer is skipped
NMS_RADIUS = 1  # keyframes: a linked pair suppresses its neighbours (DPV-SLAM's +-1)
BORDER_PX = 8
REVISIT_RATIO = 0.2  # a pair's camera distance must be below this fraction of the path between them


@dataclass
class ProximityEdge:
    frame_i: int  # old keyframe (host of the patches)
    frame_j: int  # recent keyframe (target)
    edges: int
    flow_px: float
    factor_ids: list[int]

    def as_dict(self) -> dict:
        return dict(frame_i=self.frame_i, frame_j=self.frame_j, inliers=self.edges, source="proximity",
                    flow_px=round(self.flow_px, 2))


class ProximityDetector:
    """A `LoopDetector` (loop/interfaces.py): every `proximity_every` keyframes, and at once after a
    correction, edges or pose constraints between recent keyframes and old ones nearby."""

    name = "proximity"

    def __init__(self, cfg: LoopConfig, intrinsics: Intrinsics, flow: FlowEstimator | None = None,
                 min_weight: float = 0.05) -> None:
        self.cfg = cfg
        self.min_weight = min_weight  # the backend's: weaker edges would not be inserted
        self.intr = intrinsics
        self.flow = flow
        self.images: dict[int, np.ndarray] = {}
        self.links: list[ProximityEdge] = []
        self._linked: set[tuple[int, int]] = set()
        self.rounds = 0
        self._since_round = 0
        self.timings: dict[str, list[float]] = defaultdict(list)

    def observe(self, fid: int, gray: np.ndarray) -> None:
        self.images[fid] = gray

    def forget(self, fid: int) -> None:
        self.images.pop(fid, None)

    def observed(self) -> list[int]:
        return list(self.images)

    def clear(self) -> None:
        self._linked.clear()

    def propose(self, view: MapView, keyframe: int, ctx: DetectionContext) -> Iterable[Proposal]:
        self._since_round += 1
        periodic = self._since_round >= self.cfg.proximity_every
        if periodic:
            self._since_round = 0
        if not (periodic or ctx.corrected):  # after a correction the revisit reprojects with small flow
            return []
        t0 = time.perf_counter()
        out = self.run(view, ctx.processed)
        self.timings["proximity_round"].append(time.perf_counter() - t0)  # the insertion is the closer's
        return out

    def accepted(self, proposal: Proposal, factor_ids: list[int]) -> None:
        """What the map service inserted of a round's proposals: the links, with their factors."""
        if isinstance(proposal, RetiredLinkProposal):
            c = proposal.constraint
            self.links.append(ProximityEdge(c.frame_i, c.frame_j, c.inliers, proposal.flow_px, list(factor_ids)))
        elif isinstance(proposal, ConstraintProposal):
            for (i, j, n, flow), fid in zip(proposal.pairs, factor_ids):
                self.links.append(ProximityEdge(i, j, n, flow, [fid]))
            if proposal.note:
                log.info("proximity: %d pose constraints (%s)", len(proposal.pairs), proposal.note)
        elif isinstance(proposal, ObservationProposal):
            for i, j, n, flow in proposal.pairs:
                self.links.append(ProximityEdge(i, j, n, flow, []))
            if proposal.pairs:
                self.links[-1].factor_ids = list(factor_ids)  # the round's factors (removable together)
            log.info("proximity: %d edges over %d pairs (%s)", proposal.batch.num_edges, len(proposal.pairs),
                     ", ".join(f"{i}-{j}" for i, j, _, _ in proposal.pairs))

    def _project(self, T_wc: np.ndarray, P_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        P = (P_w - T_wc[:3, 3]) @ T_wc[:3, :3]
        z = P[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.c_[self.intr.fx * P[:, 0] / z + self.intr.cx, self.intr.fy * P[:, 1] / z + self.intr.cy]
        return uv, z

    def _inside(self, uv: np.ndarray, z: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        w, h = size
        return (z > 0) & np.isfinite(uv).all(1) & (uv[:, 0] >= BORDER_PX) & (uv[:, 0] < w - BORDER_PX) & \
            (uv[:, 1] >= BORDER_PX) & (uv[:, 1] < h - BORDER_PX)

    def _old_points(self, view: MapView, old: list[int], hosted: dict[int, tuple[np.ndarray, np.ndarray]]
                    ) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per old keyframe: its patches with a map point (ids, host pixels, world points), from one read."""
        ids = [hosted[i][0] for i in old]
        if not ids:
            return {}
        P_all = view.points_w(np.concatenate(ids))
        pts: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        start = 0
        for i, pids in zip(old, ids):
            P = P_all[start:start + len(pids)]
            start += len(pids)
            keep = np.isfinite(P).all(axis=1)  # pending or left out by the backend: NaN
            if keep.sum() >= MIN_VISIBLE:
                pts[i] = (pids[keep], hosted[i][1][keep], P[keep])
        return pts

    def _score_pairs(self, recent: list[int], pts: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
                     poses: dict[int, np.ndarray], arc: dict[int, float], size: tuple[int, int]
                     ) -> list[tuple[float, int, int]]:
        """(mean flow, old, recent) of every candidate pair below the flow threshold. The old frames' points
        are projected into each recent frame in one product (thousands of pairs a round on a long drive)."""
        cfg = self.cfg
        scored: list[tuple[float, int, int]] = []
        olds = list(pts)
        if not olds:
            return scored
        ids = np.asarray(olds)
        centre = np.array([poses[i][:3, 3] for i in olds])
        along = np.array([arc[i] for i in olds])
        for j in recent:
            # a revisit, not the view ahead on a straight road: the cameras are much closer than the path
            # between them
            near = (j - ids >= cfg.min_separation) & \
                (np.linalg.norm(centre - poses[j][:3, 3], axis=1) <= REVISIT_RATIO * (arc[j] - along))
            cand = [i for i in ids[near].tolist() if (i, j) not in self._linked]
            if not cand:
                continue
            P = np.concatenate([pts[i][2] for i in cand])
            xy = np.concatenate([pts[i][1] for i in cand])
            which = np.repeat(np.arange(len(cand)), [len(pts[i][2]) for i in cand])
            uv, z = self._project(poses[j], P)
            vis = self._inside(uv, z, size)
            n = np.bincount(which[vis], minlength=len(cand))
            d = np.linalg.norm(uv[vis] - xy[vis], axis=1)
            total = np.bincount(which[vis], weights=d, minlength=len(cand))
            for k in np.flatnonzero(n >= MIN_VISIBLE).tolist():
                flow = float(total[k] / n[k])
                if flow < cfg.proximity_flow_thresh:
                    scored.append((flow, cand[k], j))
        return scored

    def run(self, view: MapView, processed: list[int]) -> list[Proposal]:
        """One proximity round over the last `proximity_every` processed keyframes: its proposals, nothing
        written (the loop closer has them inserted, then reports back through `accepted`)."""
        if self.flow is None or len(processed) < 2:
            return []
        self.rounds += 1
        cfg = self.cfg
        recent = [f for f in processed[-cfg.proximity_every:] if f in self.images and view.has_frame(f)]
        if not recent:
            return []
        newest = recent[-1]
        for f in [f for f in self.images if f < newest - cfg.proximity_lookback]:  # bounded memory
            del self.images[f]
        hosted = {f: h for f in processed if newest - cfg.proximity_lookback <= f <= newest - cfg.min_separation
                  and (h := view.hosted_by(f)) is not None}
        old = [f for f in processed if f in hosted and f in self.images and view.has_frame(f)]
        if not old:
            return []
        size = (self.images[newest].shape[1], self.images[newest].shape[0])
        span = [f for f in processed if old[0] <= f and view.has_frame(f)]
        poses = view.poses_wc(span)
        centres = np.array([poses[f][:3, 3] for f in span])
        arc = dict(zip(span, np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(centres, axis=0), axis=1))]))
        pts = self._old_points(view, old, hosted)
        scored = self._score_pairs(recent, pts, poses, arc, size)
        scored.sort()
        chosen: list[tuple[float, int, int]] = []
        order = {f: k for k, f in enumerate(processed)}
        for flow, i, j in scored:  # non-maximum suppression in keyframe order
            if any(abs(order[i] - order[a]) <= NMS_RADIUS and abs(order[j] - order[b]) <= NMS_RADIUS
                   for _, a, b in chosen):
                continue
            chosen.append((flow, i, j))
            if len(chosen) >= cfg.proximity_max_pairs:
                break
        parts = []
        points_w: dict[tuple[int, int], np.ndarray] = {}  # the world points of each pair's edges
        budget = cfg.proximity_max_edges
        for flow, i, j in chosen:
            pids, xy, P = pts[i]
            uv, z = self._project(poses[j], P)
            vis = self._inside(uv, z, size)
            if vis.sum() < MIN_VISIBLE:
                continue
            got, w = self.flow(self.images[i], self.images[j], xy[vis], uv[vis])
            ok = (w.min(axis=1) >= self.min_weight) & np.isfinite(got).all(1)
            if ok.sum() < MIN_EDGES_PER_PAIR:
                continue
            n = min(int(ok.sum()), budget)
            sel = np.flatnonzero(ok)[:n]
            parts.append((i, j, pids[vis][sel], got[sel], w[sel], flow))
            points_w[(i, j)] = P[vis][sel]
            budget -= n
            if budget <= 0:
                break
        if not parts:
            return []
        if cfg.proximity_constraint == "pose":
            return self._pose_constraints(view, parts, poses, points_w, size[0])
        # landmarks the backend froze (backend.active_keyframes) take no new observations: such a pair
        # becomes a pose constraint from the same measurements
        on_frozen = [bool(view.is_frozen(p[2]).any()) for p in parts]
        frozen = [p for p, f in zip(parts, on_frozen) if f]
        parts = [p for p, f in zip(parts, on_frozen) if not f]
        out = self._pose_constraints(view, frozen, poses, points_w, size[0]) if frozen else []
        if not parts:
            return out
        host = np.concatenate([np.full(len(p[2]), p[0], np.int64) for p in parts])
        tgt = np.concatenate([np.full(len(p[2]), p[1], np.int64) for p in parts])
        z0 = np.zeros((0,), np.int64)
        batch = FactorBatch(host, np.concatenate([p[2] for p in parts]).astype(np.int64), tgt,
                            np.concatenate([p[3] for p in parts]), np.concatenate([p[4] for p in parts]),
                            z0, z0, np.zeros((0, 2)), np.zeros((0,)), np.zeros((0, 3), np.uint8))
        for i, j, *_ in parts:
            self._linked.add((i, j))  # not proposed again
        # inserted after the pose constraints, as one batch (factor ids come back in edge order)
        out.append(ObservationProposal(batch, [(i, j, len(pid), flow) for i, j, pid, _, _, flow in parts]))
        return out

    def _pose_constraints(self, view: MapView, parts, poses, points_w, width: int) -> list[Proposal]:
        """Each measured pair as one pose constraint from PnP (loop/relative_pose.py): between frames in the
        optimisation, one `ConstraintProposal` for the round (each update linking old frames re-eliminates
        the path between them); to a retired frame, a `RetiredLinkProposal` (the loop closer decides)."""
        out: list[Proposal] = []
        found, notes = [], []
        for i, j, _, got, _, flow in parts:
            P_w, T_wi = points_w[(i, j)], poses[i]
            P_i = (P_w - T_wi[:3, 3]) @ T_wi[:3, :3]
            rel = relative_pose(P_i, got, self.intr, np.linalg.inv(T_wi) @ poses[j], width)
            if rel is None:
                log.debug("proximity %d-%d: PnP found no consistent pose", i, j)
                continue
            self._linked.add((i, j))  # not proposed again
            if view.is_retired(i):
                c = LoopConstraint(i, j, rel.T_ij[:3, :3].copy(), rel.T_ij[:3, 3].copy(), 1.0, rel.inliers,
                                   "proximity", measures_scale=False)
                out.append(RetiredLinkProposal(c, rel.T_ij, rel.covariance, flow))
                continue
            found.append(((i, j, rel.T_ij, rel.covariance, True), (i, j, rel.inliers, flow)))
            notes.append(f"{i}-{j} ({rel.inliers} inliers, {rel.residual_px:.2f} px)")
        if found:
            out.insert(0, ConstraintProposal([c for c, _ in found], [p for _, p in found], ", ".join(notes)))
        return out

    def summary(self) -> list[dict]:
        return [l.as_dict() for l in self.links]
