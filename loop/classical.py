"""Classical loop detection: ORB bag-of-words retrieval, temporal consistency, geometric verification and a
relative Sim(3) from 3-D-3-D matches (depths from the map).

The detector keeps, per keyframe, its ORB features and TF-IDF vector. `query` retrieves the best earlier
keyframe (>= `retrieval_separation` frames back, score >= `retrieval_score`) and reports a candidate only
after `temporal_consistency` consecutive queries retrieved neighbouring keyframes. `verify` matches ORB
descriptors, keeps the fundamental-matrix RANSAC inliers, lifts both sides to 3-D with map depths and fits
a Sim(3) with RANSAC + Umeyama; with `loop.pnp_refine` its rotation and translation are then measured again
by PnP (the old frame's points at their pixels in the new frame): the two cameras of a revisit stand close
together, so a point's depth error hardly moves its pixel in the new frame, while a 3-D-3-D fit takes it in
full; the scale is then the median ratio of each point's distance from the new camera in the two maps
(`depth_ratio_scale`).
"""
from __future__ import annotations

import logging
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from dinovo_slam.config import LoopConfig
from dinovo_slam.types import Intrinsics, LoopConstraint

from .interfaces import DetectionContext, LoopProposal, MapView, Proposal, Rejection
from .relative_pose import relative_pose
from .sim3 import ransac_umeyama
from .vocabulary import OrbFeatures, Vocabulary, orb_features

log = logging.getLogger("dinovo_slam.loop")

RATIO_TEST = 0.8  # Lowe's ratio for ORB matches
FUNDAMENTAL_PX = 1.5  # epipolar RANSAC threshold
DEPTH_RADIUS_PX = 4.0  # a keypoint takes the depth of the nearest map observation within this radius
CONSISTENCY_FRAMES = 30  # consecutive retrievals agree when their candidates are this close (frame ids)
TOP_K = 4  # candidates kept per query (distinct places)

# (xy (M, 2), depth (M,)) of map points observed in a frame; empty arrays if none
DepthSamples = Callable[[int], tuple[np.ndarray, np.ndarray]]


@dataclass
class Candidate:
    query: int
    match: int
    score: float


@dataclass
class Verification:
    constraint: LoopConstraint | None
    matches: int = 0
    epipolar_inliers: int = 0
    with_depth: int = 0
    reason: str = ""


def depth_ratio_scale(P_old: np.ndarray, P_new: np.ndarray, t: np.ndarray, fallback: float) -> float:
    """The Sim(3) scale p_old = s R p_new + t given the translation: per matched point, its distance from the
    new camera in the old map's units over that in the new map's (rotation keeps lengths), the median in log.
    Robust to the depth outliers a least-squares (Umeyama) scale takes in, and free of its pull by rotation
    and translation errors. `fallback` where no point is usable."""
    num = np.linalg.norm(np.asarray(P_old, float) - np.asarray(t, float)[None, :], axis=1)
    den = np.linalg.norm(np.asarray(P_new, float), axis=1)
    ok = (num > 0) & (den > 0) & np.isfinite(num) & np.isfinite(den)
    return float(np.exp(np.median(np.log(num[ok] / den[ok])))) if ok.any() else float(fallback)


def observed_depths(view: MapView, fid: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixels in frame `fid` where map points were observed, and those points' depths in `fid`."""
    if not view.has_frame(fid):
        return np.zeros((0, 2)), np.zeros((0,))
    pids, xy = view.observed_in(fid)
    if not pids.size:
        return np.zeros((0, 2)), np.zeros((0,))
    T = view.pose_wc(fid)
    P = view.points_w(pids)  # NaN where pending or left out by the backend
    P = (P - T[:3, 3]) @ T[:3, :3]
    keep = np.isfinite(P).all(axis=1) & (P[:, 2] > 0)
    return np.asarray(xy, np.float64)[keep], P[keep, 2]


class ClassicalDetector:
    """A `LoopDetector` (loop/interfaces.py): per keyframe, verified Sim(3) loops as `LoopProposal`s."""

    name = "classical"

    def __init__(self, cfg: LoopConfig, intrinsics: Intrinsics, vocab: Vocabulary, seed: int = 0) -> None:
        self.timings: dict[str, list[float]] = defaultdict(list)
        self.cfg = cfg
        self.intrinsics = intrinsics
        self.K = intrinsics.matrix()
        self.Kinv = np.linalg.inv(self.K)
        self.vocab = vocab
        self.features: dict[int, OrbFeatures] = {}
        self.bows: dict[int, np.ndarray] = {}
        # grey images of frames not yet known to be keyframes: ORB and its words (4x ORB's own time) are
        # computed for keyframes only, when the closer processes one; the frontend drops the others
        self._pending: dict[int, np.ndarray] = {}
        self._db_ids: list[int] = []
        # word-major (K, capacity): a query reads only the rows of the words it contains (an inverted file)
        self._db: np.ndarray = np.zeros((vocab.size, 0))
        self._db_mass: np.ndarray = np.zeros((0,))  # each entry's L1 norm (1, or 0 for an image without words)
        self._streak: list[list[Candidate]] = []  # the candidates of the last queries
        self.rng = np.random.default_rng(seed)

    # --- per frame ----------------------------------------------------------------------------------
    def observe(self, fid: int, gray: np.ndarray) -> None:
        self._pending[fid] = gray

    def _describe(self, fid: int) -> bool:
        """ORB features and TF-IDF vector of an observed frame (computed once); False if never observed."""
        gray = self._pending.pop(fid, None)
        if gray is not None:
            f = orb_features(gray)
            self.features[fid] = f
            self.bows[fid] = self.vocab.bow(f.desc)
        return fid in self.bows

    def observed(self) -> list[int]:
        return [*self.features, *self._pending]

    def forget(self, fid: int) -> None:
        self.features.pop(fid, None)
        self.bows.pop(fid, None)
        self._pending.pop(fid, None)

    def _append(self, fid: int, bow: np.ndarray) -> None:
        n = len(self._db_ids)
        if n == self._db.shape[1]:  # grow by doubling: appending stays O(1) amortised over long sequences
            grown = np.zeros((self.vocab.size, max(64, 2 * n)))
            grown[:, :n] = self._db[:, :n]
            self._db = grown
            self._db_mass = np.concatenate([self._db_mass[:n], np.zeros(grown.shape[1] - n)])
        self._db[:, n] = bow
        self._db_mass[n] = bow.sum()
        self._db_ids.append(fid)

    def scores(self, bow: np.ndarray) -> np.ndarray:
        """1 - |a - b|_1 / 2 against every database entry (1: the same words). For non-negative a and b,
        |a - b|_1 = |a|_1 + |b|_1 - 2 sum(min(a, b)), and min is 0 wherever the query has no word: only the
        query's words are read (~230 of 1,000; a dense difference cost 17x more at 2,500 keyframes)."""
        n = len(self._db_ids)
        if not n:
            return np.zeros((0,))
        words = np.flatnonzero(bow)
        shared = np.minimum(self._db[words, :n], bow[words, None]).sum(axis=0)
        return 1.0 - 0.5 * (self._db_mass[:n] + bow.sum()) + shared

    def retrieve(self, fid: int) -> list[Candidate]:
        """Up to TOP_K database keyframes scoring >= retrieval_score, far enough back, best first, each
        from a different place (candidates closer than CONSISTENCY_FRAMES to a better one are dropped)."""
        n = len(self._db_ids)
        if not n:
            return []
        ids = np.asarray(self._db_ids)
        s = np.where(ids <= fid - self.cfg.retrieval_separation, self.scores(self.bows[fid]), -1.0)
        out: list[Candidate] = []
        for k in np.argsort(-s):
            if s[k] < self.cfg.retrieval_score or len(out) >= TOP_K:
                break
            if all(abs(int(ids[k]) - c.match) > CONSISTENCY_FRAMES for c in out):
                out.append(Candidate(fid, int(ids[k]), float(s[k])))
        return out

    def query(self, fid: int) -> list[Candidate]:
        """Retrieve for keyframe `fid`, then add it to the database.

        Returns the candidates that are temporally consistent: each of the previous
        `temporal_consistency - 1` queries retrieved a keyframe within CONSISTENCY_FRAMES of it. Keeping the
        top few (not only the best) lets a true revisit through where repeated places outscore it.
        """
        found = self.retrieve(fid)
        self._append(fid, self.bows[fid])
        self._streak.append(found)
        need = self.cfg.temporal_consistency
        self._streak = self._streak[-need:]
        if len(self._streak) < need:
            return []
        return [c for c in found
                if all(any(abs(c.match - p.match) <= CONSISTENCY_FRAMES for p in prev) for prev in self._streak[:-1])]

    # --- the LoopDetector protocol ----------------------------------------------------------------------
    def propose(self, view: MapView, keyframe: int, ctx: DetectionContext) -> Iterable[Proposal]:
        """Retrieval for every `retrieval_every`th keyframe of the map (temporal consistency needs each query);
        the candidates are verified lazily, best first, and only when loops are allowed: the closer stops at
        the first it accepts."""
        if (len(ctx.processed) - 1) % self.cfg.retrieval_every:  # not a queried keyframe: never described
            self._pending.pop(keyframe, None)
            return ()
        t0 = time.perf_counter()
        if not self._describe(keyframe):
            return ()
        self.timings["orb"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        cands = self.query(keyframe)
        self.timings["retrieval"].append(time.perf_counter() - t0)
        if not cands or not ctx.loops_allowed:
            return ()
        return self._verified(view, keyframe, cands)

    def _verified(self, view: MapView, new: int, cands: list[Candidate]) -> Iterator[Proposal]:
        for cand in cands:
            t0 = time.perf_counter()
            v = self.verify(cand.match, new, lambda f: observed_depths(view, f))
            self.timings["verification"].append(time.perf_counter() - t0)
            if v.constraint is None:
                log.debug("loop %d-%d rejected: %s", cand.match, new, v.reason)
                yield Rejection(dict(frame_i=cand.match, frame_j=new, reason=v.reason, matches=v.matches,
                                     epipolar_inliers=v.epipolar_inliers, with_depth=v.with_depth))
                continue
            yield LoopProposal(v.constraint, cand.score)

    def accepted(self, proposal: Proposal, factor_ids: list[int]) -> None:
        self.reset_streak()  # a loop was closed here: the next one needs a streak of its own

    def clear(self) -> None:
        self.clear_database()

    def summary(self) -> list[dict]:
        return []  # its loops are the closer's (AcceptedLoop)

    def clear_database(self) -> None:
        self._db_ids, self._streak = [], []
        self._db, self._db_mass = np.zeros((self.vocab.size, 0)), np.zeros((0,))

    def reset_streak(self) -> None:
        self._streak = []

    # --- verification ---------------------------------------------------------------------------------
    def verify(self, old: int, new: int, depths: DepthSamples) -> Verification:
        fa, fb = self.features.get(old), self.features.get(new)
        if fa is None or fb is None or len(fa.desc) < 2 or len(fb.desc) < 2:
            return Verification(None, reason="no features")
        matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        pairs = matcher.knnMatch(fb.desc, fa.desc, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < RATIO_TEST * p[1].distance]
        v = Verification(None, matches=len(good))
        if len(good) < self.cfg.min_inliers:
            v.reason = "too few ORB matches"
            return v
        xb = fb.xy[[m.queryIdx for m in good]]
        xa = fa.xy[[m.trainIdx for m in good]]
        F, mask = cv2.findFundamentalMat(xa, xb, cv2.FM_RANSAC, FUNDAMENTAL_PX, 0.999)
        if F is None or mask is None:
            v.reason = "no fundamental matrix"
            return v
        inl = mask.reshape(-1).astype(bool)
        v.epipolar_inliers = int(inl.sum())
        if v.epipolar_inliers < self.cfg.min_inliers:
            v.reason = "too few epipolar inliers"
            return v
        xa, xb = xa[inl], xb[inl]
        da, db = self._depth_at(old, xa, depths), self._depth_at(new, xb, depths)
        ok = np.isfinite(da) & np.isfinite(db)
        v.with_depth = int(ok.sum())
        if v.with_depth < self.cfg.min_inliers:
            v.reason = "too few matches with map depth"
            return v
        Pa = self._lift(xa[ok], da[ok])
        Pb = self._lift(xb[ok], db[ok])
        res = ransac_umeyama(Pb, Pa, self.cfg.ransac_iters, self.cfg.ransac_thresh, self.rng)
        n_in = int(res.inliers.sum()) if res is not None else 0
        if res is None or n_in < self.cfg.min_inliers:
            v.reason = f"Sim(3) RANSAC: {n_in} inliers"
            return v
        S = res.sim3  # maps points in `new`'s camera to `old`'s: T_old^-1 T_new
        R, t, scale = S.rotation, S.translation, S.scale
        if self.cfg.pnp_refine:
            P_old = Pa[res.inliers]
            R, t, refined = self._pnp(P_old, xb[ok][res.inliers], R, t)
            if refined:
                scale = depth_ratio_scale(P_old, Pb[res.inliers], t, scale)
        v.constraint = LoopConstraint(old, new, R, t, scale, n_in, "classical")
        return v

    def _pnp(self, P_old: np.ndarray, px_new: np.ndarray, R: np.ndarray, t: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, bool]:
        """T_old^-1 T_new by PnP of the old frame's points at their pixels in the new frame, from the Sim(3)'s
        (R, t), and whether PnP gave it (the Sim(3)'s when PnP finds too few inliers: timings pnp_refine_failed)."""
        t0 = time.perf_counter()
        guess = np.eye(4)
        guess[:3, :3], guess[:3, 3] = R, t
        rp = relative_pose(P_old, px_new, self.intrinsics, guess, int(round(2.0 * self.intrinsics.cx)))
        key = "pnp_refine" if rp is not None else "pnp_refine_failed"
        self.timings[key].append(time.perf_counter() - t0)
        return (R, t, False) if rp is None else (rp.T_ij[:3, :3], rp.T_ij[:3, 3], True)

    def _lift(self, xy: np.ndarray, depth: np.ndarray) -> np.ndarray:
        rays = np.c_[xy, np.ones(len(xy))] @ self.Kinv.T
        return rays * depth[:, None]

    @staticmethod
    def _depth_at(fid: int, xy: np.ndarray, depths: DepthSamples) -> np.ndarray:
        sxy, sd = depths(fid)
        out = np.full(len(xy), np.nan)
        if len(sd) == 0:
            return out
        dist, idx = cKDTree(sxy).query(xy, k=1, distance_upper_bound=DEPTH_RADIUS_PX)
        hit = np.isfinite(dist)
        out[hit] = sd[idx[hit]]
        return out
