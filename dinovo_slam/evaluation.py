"""Trajectory evaluation with evo: ATE after Sim(3) Umeyama alignment (the paper's metric) and RPE.

Protocol (REFERENCE.md, "Evaluation protocol"): associate estimate and ground truth by timestamp (nearest,
at most `max_time_diff` seconds apart, evo's `associate_trajectories`), align the estimate onto the ground
truth with Umeyama (Sim(3) by default: `ape(..., align=True, correct_scale=True)`), then the ATE is the
translation error of the aligned estimate. When neither trajectory has real timestamps (KITTI files without
a times file) the poses are associated by index instead, and the two must have the same number of poses.

`scale` is the factor the alignment applies to the estimate to bring it onto the ground truth
(p_gt ~ scale * R p_est + t): an estimate that is 2.5 times too large gives scale = 1/2.5 = 0.4.
"""
from __future__ import annotations

import copy
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from dinovo_slam.errors import DinovoError, TrajectoryError
from dinovo_slam.trajectory import PathLike, Trajectory, read_trajectory

ALIGNMENTS = ("sim3", "se3", "none")
MIN_MATCHED_POSES = 3
DEFAULT_MAX_TIME_DIFF = 0.01  # seconds, as DPVO / DROID-SLAM / the paper


def umeyama_alignment(x: np.ndarray, y: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """evo's Umeyama: (R, t, s) minimising sum |y_i - (s R x_i + t)|^2 for (3, N) point matrices x, y."""
    from evo.core.geometry import umeyama_alignment as _umeyama

    return _umeyama(np.asarray(x, np.float64), np.asarray(y, np.float64), with_scale)


@dataclass
class Metrics:
    """Result of `evaluate`. Distances in metres, angles in degrees.

    ate_*: absolute translation error of the aligned estimate over the matched poses.
    rpe_*: relative pose error between consecutive matched poses (delta 1 frame) of the aligned estimate.
    scale: scale applied to the estimate by the alignment (1.0 for "se3" and "none").
    path_length_m: length of the matched ground-truth path; ate_percent_of_path = 100 * ate_rmse / it.
    alignment_sim3: 4x4 [[s R, t], [0, 1]] mapping estimate coordinates onto ground-truth coordinates.
    association: "time" or "index".
    """

    ate_rmse_m: float
    ate_mean_m: float
    ate_median_m: float
    ate_max_m: float
    ate_std_m: float
    rpe_trans_rmse_m: float
    rpe_rot_rmse_deg: float
    scale: float
    matched_poses: int
    path_length_m: float
    ate_percent_of_path: float
    align: str
    association: str
    max_time_diff_s: float
    alignment_sim3: np.ndarray = field(repr=False)
    aligned_estimate: Trajectory | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        """JSON-ready dict (no trajectories; alignment as nested lists)."""
        d = {k: v for k, v in asdict(self).items() if k not in ("aligned_estimate", "alignment_sim3")}
        d["alignment_sim3"] = np.asarray(self.alignment_sim3).tolist()
        # JSON has no NaN/inf: a quantity that is undefined (e.g. % of a zero-length path) becomes null
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def associate(est: Trajectory, gt: Trajectory, max_time_diff: float = DEFAULT_MAX_TIME_DIFF) -> tuple[Trajectory, Trajectory, str]:
    """Matched (est, gt) copies of equal length and the association kind ("time" or "index")."""
    est_name, gt_name = est.source or "estimate", gt.source or "ground truth"
    if len(est) == 0 or len(gt) == 0:
        raise TrajectoryError(f"{est_name if len(est) == 0 else gt_name}: trajectory has no poses")
    if not est.has_timestamps and not gt.has_timestamps:
        if len(est) != len(gt):
            raise TrajectoryError(
                f"{est_name} has {len(est)} poses and {gt_name} {len(gt)}: without timestamps (KITTI files, "
                "no times file) poses are associated by index, so the counts must match; give times files"
            )
        return est.subset(np.arange(len(est))), gt.subset(np.arange(len(gt))), "index"
    if est.has_timestamps != gt.has_timestamps:
        no_ts = est_name if not est.has_timestamps else gt_name
        raise TrajectoryError(
            f"{no_ts} has no timestamps (KITTI format without a times file) but its partner has: give its "
            "times file (--gt-times for the ground truth) or use TUM files"
        )
    from evo.core import sync

    try:
        gt_m, est_m = sync.associate_trajectories(gt.to_evo(), est.to_evo(), max_diff=max_time_diff)
    except sync.SyncException:
        raise TrajectoryError(
            f"no timestamps of {est_name} ({est.timestamps[0]:.6f}..{est.timestamps[-1]:.6f} s) match "
            f"{gt_name} ({gt.timestamps[0]:.6f}..{gt.timestamps[-1]:.6f} s) within {max_time_diff} s"
        ) from None
    return (
        Trajectory.from_evo(est_m, source=est.source),
        Trajectory.from_evo(gt_m, source=gt.source),
        "time",
    )


def evaluate(
    est: Trajectory,
    gt: Trajectory,
    max_time_diff: float = DEFAULT_MAX_TIME_DIFF,
    align: str = "sim3",
) -> Metrics:
    """ATE / RPE of `est` against `gt` (see the module docstring for the protocol).

    align: "sim3" (Umeyama with scale, the paper's metric), "se3" (rigid) or "none".
    RPE (delta 1 frame, translation part and rotation angle) is computed on the estimate aligned the same way.
    """
    if align not in ALIGNMENTS:
        raise TrajectoryError(f"unknown alignment {align!r}; expected one of {', '.join(ALIGNMENTS)}")
    from evo import EvoException
    from evo.core import metrics
    from evo.main_ape import ape
    from evo.main_rpe import rpe

    est_m, gt_m, association = associate(est, gt, max_time_diff)
    n = len(est_m)
    if n < MIN_MATCHED_POSES:
        raise TrajectoryError(
            f"only {n} poses of {est.source or 'the estimate'} match {gt.source or 'the ground truth'} "
            f"(association by {association}, max time difference {max_time_diff} s); at least "
            f"{MIN_MATCHED_POSES} are needed"
        )
    ref, est_evo = gt_m.to_evo(), est_m.to_evo()
    try:
        ape_res = ape(
            ref,
            est_evo,  # aligned in place by evo
            metrics.PoseRelation.translation_part,
            align=align != "none",
            correct_scale=align == "sim3",
        )
        aligned = est_evo
        rpe_t = rpe(copy.deepcopy(ref), copy.deepcopy(aligned), metrics.PoseRelation.translation_part,
                    delta=1, delta_unit=metrics.Unit.frames)
        rpe_r = rpe(copy.deepcopy(ref), copy.deepcopy(aligned), metrics.PoseRelation.rotation_angle_deg,
                    delta=1, delta_unit=metrics.Unit.frames)
    except EvoException as exc:
        raise TrajectoryError(
            f"cannot evaluate {est.source or 'the estimate'} against {gt.source or 'the ground truth'}: {exc}"
        ) from None
    sim3 = ape_res.np_arrays.get("alignment_transformation_sim3")
    if sim3 is None:
        sim3 = np.eye(4)
    sim3 = np.asarray(sim3, dtype=np.float64)
    scale = float(np.cbrt(np.linalg.det(sim3[:3, :3])))
    stats = ape_res.stats
    path_length = gt_m.path_length
    return Metrics(
        ate_rmse_m=float(stats["rmse"]),
        ate_mean_m=float(stats["mean"]),
        ate_median_m=float(stats["median"]),
        ate_max_m=float(stats["max"]),
        ate_std_m=float(stats["std"]),
        rpe_trans_rmse_m=float(rpe_t.stats["rmse"]),
        rpe_rot_rmse_deg=float(rpe_r.stats["rmse"]),
        scale=scale,
        matched_poses=n,
        path_length_m=float(path_length),
        ate_percent_of_path=float(100.0 * stats["rmse"] / path_length) if path_length > 0 else float("nan"),
        align=align,
        association=association,
        max_time_diff_s=float(max_time_diff),
        alignment_sim3=sim3,
        aligned_estimate=Trajectory.from_evo(aligned, has_timestamps=est_m.has_timestamps, source=est.source),
    )


def apply_sim3(traj: Trajectory, sim3: np.ndarray) -> Trajectory:
    """The trajectory moved by a similarity [[s R, t], [0, 1]]: positions s R p + t, rotations R R_i."""
    sim3 = np.asarray(sim3, dtype=np.float64)
    s = float(np.cbrt(np.linalg.det(sim3[:3, :3])))
    r, t = sim3[:3, :3] / s, sim3[:3, 3]
    poses = traj.poses.copy()
    poses[:, :3, :3] = r @ traj.rotations
    poses[:, :3, 3] = s * traj.positions @ r.T + t
    return Trajectory(traj.timestamps.copy(), poses, traj.has_timestamps, traj.source)


def constant_velocity_line(gt_positions: np.ndarray, timestamps: np.ndarray | None = None) -> np.ndarray:
    """The trivial baseline, a straight line at constant velocity, after the Sim(3) alignment of `evaluate`:
    p_k = (t_k - t_0) v (p_k = k v without timestamps) for any v != 0. Direction and speed of v do not
    matter (s R v ranges over every vector), so the aligned line is the least-squares straight-line fit of the
    ground truth against time. It is computed in closed form because evo's Umeyama refuses collinear points
    (degenerate covariance). Returns the aligned line's positions, (N, 3).

    gt_positions: (N, 3) ground-truth positions (metres), N >= 3; timestamps: (N,) seconds or None.
    """
    p = np.asarray(gt_positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise TrajectoryError(f"ground-truth positions must have shape (N, 3), got {p.shape}")
    n = p.shape[0]
    if n < MIN_MATCHED_POSES:
        raise TrajectoryError(f"{n} ground-truth positions; at least {MIN_MATCHED_POSES} are needed")
    t = np.arange(n, dtype=np.float64) if timestamps is None else np.asarray(timestamps, np.float64).reshape(-1)
    if t.shape[0] != n:
        raise TrajectoryError(f"{t.shape[0]} timestamps for {n} ground-truth positions")
    if not np.all(np.isfinite(t)) or not np.all(np.isfinite(p)):
        raise TrajectoryError("ground-truth positions and timestamps must be finite")
    tc = t - t.mean()
    denom = float(tc @ tc)
    if denom <= 0.0:
        raise TrajectoryError("all timestamps are equal: a constant-velocity baseline needs elapsed time")
    mean = p.mean(axis=0)
    w = (tc @ (p - mean)) / denom  # aligned velocity s R v, (3,)
    return mean + np.outer(tc, w)


def constant_velocity_ate(gt_positions: np.ndarray, timestamps: np.ndarray | None = None) -> float:
    """ATE RMSE (Sim(3) aligned) of the constant-velocity straight line (`constant_velocity_line`): the floor a
    method must beat; an estimate no better than this has recovered nothing of the path's shape."""
    resid = np.asarray(gt_positions, np.float64) - constant_velocity_line(gt_positions, timestamps)
    return float(np.sqrt(np.mean(np.sum(resid * resid, axis=1))))


def window_scale_ratios(aligned_positions: np.ndarray, gt_positions: np.ndarray, window: int = 50) -> np.ndarray:
    """Scale drift: estimated / true path length over consecutive `window`-frame windows, for an estimate
    already Sim(3)-aligned to the ground truth once for the whole run (`Metrics.aligned_estimate`). A run
    without drift gives ~1 everywhere; windows of a tail shorter than half a window are left out."""
    a = np.asarray(aligned_positions, np.float64)
    g = np.asarray(gt_positions, np.float64)
    if a.shape != g.shape or a.ndim != 2 or a.shape[1] != 3:
        raise TrajectoryError(f"positions must be two (N, 3) arrays of one shape, got {a.shape} and {g.shape}")
    da = np.linalg.norm(np.diff(a, axis=0), axis=1)
    dg = np.linalg.norm(np.diff(g, axis=0), axis=1)
    out = []
    for s in range(0, len(dg), window):
        e = min(s + window, len(dg))
        if e - s < max(1, window // 2) and out:
            break
        true = dg[s:e].sum()
        out.append(da[s:e].sum() / true if true > 0 else np.nan)
    return np.asarray(out)


def _human_report(m: Metrics, files: list[Path]) -> str:
    lines = [
        f"ATE RMSE: {m.ate_rmse_m:.6f} m",
        f"RPE trans RMSE: {m.rpe_trans_rmse_m:.6f} m (delta 1 frame)",
        f"RPE rot RMSE: {m.rpe_rot_rmse_deg:.6f} deg (delta 1 frame)",
        f"ATE mean / median / max: {m.ate_mean_m:.6f} / {m.ate_median_m:.6f} / {m.ate_max_m:.6f} m",
        f"Alignment: {m.align}, scale {m.scale:.6f}",
        f"Matched poses: {m.matched_poses} (by {m.association})",
        f"GT path length: {m.path_length_m:.3f} m (ATE {m.ate_percent_of_path:.4f} % of path)",
    ]
    lines += [f"Wrote {f}" for f in files]
    return "\n".join(lines)


def eval_command(
    est_path: PathLike,
    gt_path: PathLike,
    gt_times: PathLike | None = None,
    est_times: PathLike | None = None,
    json_out: bool = False,
    out_dir: PathLike | None = None,
    *,
    align: str = "sim3",
    max_time_diff: float = DEFAULT_MAX_TIME_DIFF,
) -> int:
    """`dinovo eval EST GT [--gt-times FILE] [--json]`: evaluate, print, write `<est stem>_eval.{json,png}`.

    Prints "ATE RMSE: <m> m" first, then the RPE lines and the rest; with `json_out` prints the JSON instead.
    Files go next to the estimate, or into `out_dir` (created). Returns 0, or 1 after printing the error
    of a bad input (any DinovoError) to stderr.
    """
    from dinovo_slam.plotting import plot_trajectories

    try:
        est = read_trajectory(est_path, times=est_times)
        gt = read_trajectory(gt_path, times=gt_times)
        m = evaluate(est, gt, max_time_diff=max_time_diff, align=align)
        folder = Path(out_dir) if out_dir is not None else Path(est_path).parent
        folder.mkdir(parents=True, exist_ok=True)
        stem = Path(est_path).stem
        json_path, png_path = folder / f"{stem}_eval.json", folder / f"{stem}_eval.png"
        report = {
            "estimate": str(est_path),
            "ground_truth": str(gt_path),
            "estimate_times": str(est_times) if est_times is not None else None,
            "ground_truth_times": str(gt_times) if gt_times is not None else None,
            **m.to_dict(),
            "plot": str(png_path),
        }
        text = json.dumps(report, indent=2)
        json_path.write_text(text + "\n", encoding="utf-8")
        plot_trajectories(png_path, gt, est, title=Path(est_path).name, metrics=m)
    except DinovoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(text if json_out else _human_report(m, [json_path, png_path]))
    return 0


__all__ = [
    "ALIGNMENTS",
    "Metrics",
    "apply_sim3",
    "associate",
    "constant_velocity_ate",
    "constant_velocity_line",
    "eval_command",
    "evaluate",
    "umeyama_alignment",
    "window_scale_ratios",
]
