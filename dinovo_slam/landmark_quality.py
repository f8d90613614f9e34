"""What the map knows about each of its landmarks, and the rule `dinovo export` keeps them by.

Everything is computed from `map.npz` alone (map_io.MapData): the final keyframe poses and every observation
(`obs_point`, `obs_frame`, `obs_xy`; the host observation included), so it needs no ground truth and holds in
the map's own, arbitrary, monocular units. Per landmark:

- **observations**: the keyframes that observe it.
- **behind**: it lies behind (z <= 0) a keyframe that observes it.
- **residual**: its reprojection residual scale under the final poses, sqrt(sum |e|^2 / (2n - 3)) px over its n
  observations (2n measurements, 3 unknowns: the scale of the noise, not of what the point absorbed).
- **pixel sigma** of the map: the median of those residual scales (at least `MIN_PIXEL_SIGMA_PX`).
- **position sigma**: the 1-sigma uncertainty of the landmark in its worst direction (in practice along its
  rays), sqrt of the largest eigenvalue of (sum_j J_j^T J_j)^-1 times the pixel sigma, J_j the Jacobian of its
  projection into observing keyframe j with the pose held: what the triangulation baseline (parallax between
  its rays), the number of observations and the range give together. Near-parallel rays give a huge sigma.
- **range**: the distance to its nearest observing camera.
- **parallax**: the largest angle between its first observing ray and another one (reported only: the
  position sigma is what the rule uses).

The rule (`judge`): a landmark goes, for the first reason that applies, when it has fewer than
`MIN_OBSERVATIONS` keyframes (one ray fixes no depth), lies behind one of them, has a residual scale above
`RESIDUAL_SIGMAS` x the map's pixel sigma (at least `MIN_RESIDUAL_PX`), a position sigma above
`MAX_RELATIVE_SIGMA` of its range, or a range above `FAR_RANGE_FRACTION` x the map's median range.

Why range: measured on the demo world and one development seed of the 600-frame `driving_loop` (`-c
kitti_loop`, classical frontend), a landmark's distance to the true surface grows with its range (median
0.09 m at 0.3-0.5 x the median range, 0.25 m at 1-1.2 x, 0.7 m at 2-3 x, 1.4 m beyond) far more than with
any other quantity above: the trajectory's pose and scale errors (ATE 0.4 m there) act on a point through
its range, and the near points' errors follow their camera's (correlation 0.6). Ranking by the position
sigma alone, by parallax, by the number of observations, or by a table over range and parallax fitted to one
world did no better at keeping half of the points within 0.2 m. Residuals after the backend's optimisation
are small (pixel sigma 0.18 px) and do not predict the error; they catch outliers (observations the final
poses contradict). The median range is the map's own scale, so the rule reads the same in any unit and
needs no ground truth. The limit's cost depends on the drift: on a short drive with little of it (the first
40 frames of the 150-frame test drive, ATE 5 cm) the far points are hardly worse, and it drops more good
points than it needs to (63 % of those within 0.2 m there; `--max-range 1.5` keeps 94 % at the same median).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import DinovoError
from .map_io import MapData

MIN_OBSERVATIONS = 2  # keyframes: a landmark seen from one keyframe only has no triangulated depth
RESIDUAL_SIGMAS = 5.0  # a residual scale this many pixel sigmas above the map's is an outlier ...
MIN_RESIDUAL_PX = 0.5  # ... and never one below this (sub-pixel: within what any tracker resolves)
MIN_PIXEL_SIGMA_PX = 0.1  # pixel noise is taken as at least this (trackers interpolate; exact maps have none)
MAX_RELATIVE_SIGMA = 0.03  # position sigma / range: above 3 % (1 sigma) the rays fix no usable depth
FAR_RANGE_FRACTION = 0.85  # landmarks farther than this x the median range from every observing camera go
MIN_DEPTH = 1e-9  # map units: a landmark this close to a camera's image plane, or behind it, is behind
SINGULAR_RATIO = 1e-12  # an information matrix whose smallest eigenvalue is below this x its largest entry
#                         fixes no position (rays all parallel): sigma inf
OBSERVATION_CHUNK = 500_000  # observations per chunk of Jacobians (bounds memory on long maps)

REASONS = ("too_few_observations", "behind_camera", "large_residual", "uncertain_depth", "far")
WHY = {
    "too_few_observations": f"seen from fewer than {MIN_OBSERVATIONS} keyframes: one ray fixes no depth",
    "behind_camera": "behind a keyframe that observes it",
    "large_residual": "reprojection residual scale above the threshold under the final poses (an outlier)",
    "uncertain_depth": f"1-sigma position uncertainty above {MAX_RELATIVE_SIGMA:.0%} of its range "
                       "(near-parallel rays, too short a baseline)",
    "far": "farther from every observing camera than the range limit (error grows with range)",
}


class LandmarkError(DinovoError):
    """The map's observations name points or keyframes it does not hold."""


@dataclass
class LandmarkStats:
    """Per landmark (rows of MapData.point_ids) quantities of the module docstring."""

    observations: np.ndarray  # (P,) int64
    behind: np.ndarray  # (P,) bool
    residual_px: np.ndarray  # (P,) residual scale, px (0 with fewer than 2 observations)
    sigma_unit: np.ndarray  # (P,) position sigma for a pixel sigma of 1 px, map units (inf: degenerate)
    range: np.ndarray  # (P,) nearest observing camera, map units (inf: not observed)
    parallax_deg: np.ndarray  # (P,)

    @property
    def num_points(self) -> int:
        return int(self.observations.shape[0])


@dataclass
class KeepRule:
    """The thresholds of `judge` (module constants by default)."""

    min_observations: int = MIN_OBSERVATIONS
    residual_sigmas: float = RESIDUAL_SIGMAS
    min_residual_px: float = MIN_RESIDUAL_PX
    max_relative_sigma: float = MAX_RELATIVE_SIGMA
    far_range_fraction: float = FAR_RANGE_FRACTION  # 0 or inf: no range limit


@dataclass
class Judgement:
    """Why each landmark goes (`reason[i]`: 0 = kept, k = REASONS[k - 1], the first that applies), the values
    the thresholds took on this map, and how many landmarks each test alone flags."""

    reason: np.ndarray  # (P,) int8
    pixel_sigma_px: float
    residual_threshold_px: float
    median_range: float  # map units
    range_limit: float  # map units (inf: none)
    flagged: dict[str, int]

    @property
    def keep(self) -> np.ndarray:
        return self.reason == 0

    def removed(self) -> dict[str, int]:
        return {name: int(np.sum(self.reason == k + 1)) for k, name in enumerate(REASONS)}


# --- per-observation geometry --------------------------------------------------------------------------------
def observation_rows(m: MapData) -> tuple[np.ndarray, np.ndarray]:
    """Rows into point_ids and frame_ids of each observation (a map from build_map holds only known ids)."""
    prow, frow = _rows_of(m.point_ids, m.obs_point), _rows_of(m.frame_ids, m.obs_frame)
    if not (np.array_equal(m.point_ids[prow], m.obs_point) and np.array_equal(m.frame_ids[frow], m.obs_frame)):
        raise LandmarkError("the map's observations name points or keyframes it does not hold (map.npz edited?)")
    return prow, frow


def _rows_of(ids: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Row of each wanted id in ids (some row, possibly wrong, where it is missing: the caller checks)."""
    if len(ids) == 0:
        return np.zeros(len(wanted), np.int64)
    order = np.argsort(ids, kind="stable")
    return order[np.clip(np.searchsorted(ids, wanted, sorter=order), 0, len(ids) - 1)]


def camera_coordinates(m: MapData, prow: np.ndarray, frow: np.ndarray) -> np.ndarray:
    """(M, 3) each observed landmark in its observing camera's frame (x right, y down, z forward)."""
    R = m.poses_wc[frow, :3, :3]
    return np.einsum("nji,nj->ni", R, m.points_w[prow] - m.poses_wc[frow, :3, 3])  # R^T (X - C)


def projection_jacobians(m: MapData, pc: np.ndarray, frow: np.ndarray) -> np.ndarray:
    """(M, 2, 3) d(pixel)/d(world point) of each observation, the keyframe pose held."""
    fx, fy = float(m.intrinsics[0]), float(m.intrinsics[1])
    z = np.maximum(pc[:, 2], MIN_DEPTH)
    Jc = np.zeros((len(z), 2, 3))
    Jc[:, 0, 0] = fx / z
    Jc[:, 0, 2] = -fx * pc[:, 0] / z**2
    Jc[:, 1, 1] = fy / z
    Jc[:, 1, 2] = -fy * pc[:, 1] / z**2
    return np.einsum("nab,ncb->nac", Jc, m.poses_wc[frow, :3, :3])  # Jc @ R^T


def information(m: MapData, pc: np.ndarray, prow: np.ndarray, frow: np.ndarray) -> np.ndarray:
    """(P, 3, 3) sum over each landmark's observations of J^T J (unit pixel noise), in chunks of
    `OBSERVATION_CHUNK` (long maps hold millions of observations)."""
    info = np.zeros((m.num_points, 9))
    for lo in range(0, len(prow), OBSERVATION_CHUNK):
        sl = slice(lo, lo + OBSERVATION_CHUNK)
        J = projection_jacobians(m, pc[sl], frow[sl])
        JtJ = np.einsum("nab,nac->nbc", J, J).reshape(-1, 9)
        for k in range(9):
            info[:, k] += np.bincount(prow[sl], JtJ[:, k], m.num_points)
    return info.reshape(-1, 3, 3)


def position_sigma_unit(info: np.ndarray) -> np.ndarray:
    """sqrt of the largest eigenvalue of info^-1 per (P, 3, 3) information matrix (inf where singular)."""
    lam_min = np.linalg.eigvalsh(info)[:, 0]
    scale = np.maximum(np.abs(info).max(axis=(1, 2)), np.finfo(float).tiny)
    with np.errstate(divide="ignore"):
        return np.where(lam_min > SINGULAR_RATIO * scale, 1.0 / np.sqrt(np.maximum(lam_min, 0.0)), np.inf)


def residual_scale(m: MapData, pc: np.ndarray, prow: np.ndarray, observations: np.ndarray) -> np.ndarray:
    """Per landmark sqrt(sum |e|^2 / (2n - 3)) px of its n observations' reprojection errors (0 for n < 2)."""
    z = np.maximum(pc[:, 2], MIN_DEPTH)
    fx, fy, cx, cy = (float(v) for v in m.intrinsics)
    uv = np.stack([fx * pc[:, 0] / z + cx, fy * pc[:, 1] / z + cy], axis=1)
    sq = np.bincount(prow, np.sum((uv - m.obs_xy) ** 2, axis=1), m.num_points)
    return np.where(observations >= 2, np.sqrt(sq / np.maximum(2 * observations - 3, 1)), 0.0)


def nearest(values: np.ndarray, prow: np.ndarray, n: int) -> np.ndarray:
    """Per landmark, the smallest of its observations' values (inf without observations)."""
    out = np.full(n, np.inf)
    np.minimum.at(out, prow, values)
    return out


def first_ray_parallax(rays: np.ndarray, prow: np.ndarray, frow: np.ndarray, n: int) -> np.ndarray:
    """Per landmark, the largest angle (deg) between its earliest keyframe's ray and another observing ray."""
    order = np.lexsort((frow, prow))
    starts = order[np.r_[True, prow[order][1:] != prow[order][:-1]]]
    first = np.zeros((n, 3))
    first[prow[starts]] = rays[starts]
    cos = np.einsum("ij,ij->i", rays, first[prow])
    min_cos = np.ones(n)
    np.minimum.at(min_cos, prow, cos)
    return np.degrees(np.arccos(np.clip(min_cos, -1.0, 1.0)))


def landmark_stats(m: MapData) -> LandmarkStats:
    """The per-landmark quantities of the module docstring under the map's final poses."""
    P = m.num_points
    prow, frow = observation_rows(m)
    pc = camera_coordinates(m, prow, frow)
    obs = np.bincount(prow, minlength=P).astype(np.int64)
    dist = np.linalg.norm(pc, axis=1)
    rays = (m.points_w[prow] - m.poses_wc[frow, :3, 3]) / np.maximum(dist, MIN_DEPTH)[:, None]
    return LandmarkStats(obs, np.bincount(prow, pc[:, 2] <= MIN_DEPTH, P) > 0, residual_scale(m, pc, prow, obs),
                         position_sigma_unit(information(m, pc, prow, frow)), nearest(dist, prow, P),
                         first_ray_parallax(rays, prow, frow, P))


# --- the rule ------------------------------------------------------------------------------------------------
def pixel_sigma(stats: LandmarkStats, rule: KeepRule) -> float:
    """The map's pixel noise: the median residual scale of its triangulated landmarks (with a floor)."""
    ok = (stats.observations >= max(rule.min_observations, 2)) & ~stats.behind
    typical = float(np.median(stats.residual_px[ok])) if ok.any() else 0.0
    return max(typical, MIN_PIXEL_SIGMA_PX)


def range_limit(stats: LandmarkStats, fraction: float) -> tuple[float, float]:
    """(median range, range limit) in map units; no limit (inf) for a fraction of 0 or inf."""
    finite = np.isfinite(stats.range)
    median = float(np.median(stats.range[finite])) if finite.any() else float("nan")
    if not fraction or not np.isfinite(fraction) or not np.isfinite(median):
        return median, float("inf")
    return median, float(fraction) * median


def judge(stats: LandmarkStats, rule: KeepRule | None = None) -> Judgement:
    """Which landmarks the export keeps, and why each other one goes (module docstring)."""
    rule = rule or KeepRule()
    sigma_px = pixel_sigma(stats, rule)
    res_thr = max(rule.residual_sigmas * sigma_px, rule.min_residual_px)
    median, limit = range_limit(stats, rule.far_range_fraction)
    with np.errstate(invalid="ignore"):
        relative = sigma_px * stats.sigma_unit / stats.range
    tests = [stats.observations < rule.min_observations,
             stats.behind,
             stats.residual_px > res_thr,
             ~(relative <= rule.max_relative_sigma),  # NaN / inf (degenerate) fail too
             ~(stats.range <= limit)]
    reason = np.zeros(stats.num_points, np.int8)
    for k, bad in enumerate(tests):
        reason[(reason == 0) & bad] = k + 1
    return Judgement(reason, sigma_px, res_thr, median, limit,
                     {name: int(bad.sum()) for name, bad in zip(REASONS, tests)})


def summary(stats: LandmarkStats, j: Judgement, rule: KeepRule,
            metres_per_unit: float | None = None) -> dict[str, Any]:
    """The landmark part of export_ply.json: the thresholds as they came out on this map, how many landmarks
    each test alone flags, and the median quality of those kept (the counts per reason: Judgement.removed)."""
    keep = j.keep

    def metres(x: float) -> float | None:
        return None if metres_per_unit is None or not np.isfinite(x) else float(x * metres_per_unit)

    def med(x: np.ndarray) -> float | None:
        x = x[np.isfinite(x)]
        return float(np.median(x)) if x.size else None

    return {"landmarks": stats.num_points, "kept": int(keep.sum()), "flagged_by_each_test": j.flagged,
            "thresholds": {"min_observations": rule.min_observations,
                           "pixel_sigma_px": j.pixel_sigma_px,
                           "residual_threshold_px": j.residual_threshold_px,
                           "max_relative_sigma": rule.max_relative_sigma,
                           "far_range_fraction": rule.far_range_fraction,
                           "median_range": j.median_range, "median_range_m": metres(j.median_range),
                           "range_limit": j.range_limit if np.isfinite(j.range_limit) else None,
                           "range_limit_m": metres(j.range_limit)},
            "kept_median": {"observations": med(stats.observations[keep].astype(float)),
                            "parallax_deg": med(stats.parallax_deg[keep]),
                            "residual_px": med(stats.residual_px[keep]),
                            "range": med(stats.range[keep])}}


__all__ = ["FAR_RANGE_FRACTION", "Judgement", "KeepRule", "LandmarkError", "LandmarkStats", "MAX_RELATIVE_SIGMA",
           "REASONS", "WHY", "judge", "landmark_stats", "pixel_sigma", "summary"]
