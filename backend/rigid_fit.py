"""The Sim(3) that best explains how a loop correction moves a set of poses, and what it leaves unexplained.

A loop correction's pose graph bends the whole drive; the part still in iSAM2 (the active region of a long
drive) usually moves almost as one rigid body, scaled. Such a correction can be applied as a change of the
world frame instead of a re-seed (IsamBackend.reseed): the region keeps its values, the rest of the map is
moved by the inverse similarity, and the loop's constraint pulls the region's small remaining deformation in
with an ordinary iSAM2 update.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Similarity:
    """x_new = s R x_old + t (a map's change of world frame); a pose T_wc maps to [R R_c, s R t_c + t]."""

    s: float
    R: np.ndarray
    t: np.ndarray

    def inverse(self) -> "Similarity":
        Rt = self.R.T
        return Similarity(1.0 / self.s, Rt, -(Rt @ self.t) / self.s)

    def pose(self, T: np.ndarray) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3] = self.R @ T[:3, :3]
        out[:3, 3] = self.s * (self.R @ T[:3, 3]) + self.t
        return out


@dataclass(frozen=True)
class RigidFit:
    """The similarity fitted to a region's motion and its largest residuals: position in the region's keyframe
    steps (median distance between consecutive frames), rotation in degrees, and the largest ratio of a
    frame's structure scale to their geometric mean."""

    similarity: Similarity
    steps: float
    deg: float
    scale_ratio: float

    def within(self, max_steps: float, max_deg: float, max_scale_ratio: float) -> bool:
        return self.steps <= max_steps and self.deg <= max_deg and self.scale_ratio <= max_scale_ratio

    def as_dict(self) -> dict[str, float]:
        return dict(scale=round(self.similarity.s, 5), steps=round(self.steps, 3), deg=round(self.deg, 3),
                    scale_ratio=round(self.scale_ratio, 4))


def _angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def fit_similarity(old_wc: Mapping[int, np.ndarray], new_wc: Mapping[int, np.ndarray],
                   scales: Mapping[int, float] | None, anchor: Sequence[int] = ()) -> RigidFit | None:
    """The similarity taking the frames' poses `old_wc` to `new_wc` (a frame missing from `new_wc` does not
    move), and how far the frames are from it. None for fewer than two frames.

    Rotation: the chordal mean of the frames' rotation changes (a straight stretch of road fixes no rotation
    about its own line through its centres); scale: the least-squares scale of the centres (a region that
    does not move apart: the mean structure scale); translation: from the centroids. `scales` (per frame,
    missing: 1; None: all 1): the structure scales the correction gives the frames, whose spread about
    their geometric mean is `scale_ratio`.

    `anchor` (frames of `old_wc`): the similarity that moves these exactly instead (their rotation change and
    centre; scale: their structure scale). IsamBackend anchors the region's oldest frames, next to the
    retired map: a similarity fitted to the whole region leaves a step between the two at the boundary
    (1-2 keyframe steps per correction on the city tour, which the retired map keeps), while one held at
    the anchors leaves the deformation at the region's newest end, where the loop's constraint acts.
    """
    frames = sorted(old_wc)
    if len(frames) < 2:
        return None
    To = np.stack([old_wc[f] for f in frames])
    Tn = np.stack([new_wc.get(f, old_wc[f]) for f in frames])
    k = np.array([float(scales.get(f, 1.0)) for f in frames]) if scales is not None else np.ones(len(frames))
    k_mean = float(np.exp(np.log(k).mean()))
    co, cn = To[:, :3, 3], Tn[:, :3, 3]
    held = np.isin(np.asarray(frames), np.asarray(list(anchor), dtype=np.int64))
    sel = held if held.any() else np.ones(len(frames), dtype=bool)
    M = np.einsum("nij,nkj->ik", Tn[sel, :3, :3], To[sel, :3, :3])  # sum of R_new R_old^T
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))]) @ Vt
    if held.any():
        s = float(np.exp(np.log(k[held]).mean()))
        t = cn[held].mean(0) - s * (R @ co[held].mean(0))
    else:
        # the scale that places the centres (a pose graph's per-frame scales vary along a region; their
        # mean, applied about the centroid, left residuals of 2-5 keyframe steps on the city tour's region)
        do, dn = co - co.mean(0), cn - cn.mean(0)
        spread = float((do ** 2).sum())
        s = float(np.einsum("ni,ni->", dn, do @ R.T) / spread) if spread > 1e-12 else k_mean
        if not (math.isfinite(s) and s > 0.0):
            s = k_mean
        t = cn.mean(0) - s * (R @ co.mean(0))
    step = float(np.median(np.linalg.norm(np.diff(co, axis=0), axis=1)))
    dt = np.linalg.norm(cn - (s * co @ R.T + t), axis=1) / s  # in the region's own (old) units
    dr = max(_angle_deg(Tn[n, :3, :3].T @ R @ To[n, :3, :3]) for n in range(len(frames)))
    steps = float(dt.max() / step) if step > 0.0 else (0.0 if dt.max() == 0.0 else math.inf)
    return RigidFit(Similarity(s, R, t), steps, dr, float(np.exp(np.abs(np.log(k / k_mean)).max())))
