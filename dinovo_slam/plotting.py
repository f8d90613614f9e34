"""Trajectory plots (PNG). Rendered with matplotlib's Agg canvas directly: no display, no pyplot state,
and the process-wide matplotlib backend is left alone."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dinovo_slam.trajectory import PathLike, Trajectory

if TYPE_CHECKING:
    from dinovo_slam.evaluation import Metrics

AXIS_NAMES = ("x", "y", "z")
FIGURE_SIZE_IN = (7.0, 6.0)
DPI = 120


def top_view_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two coordinate axes with the largest extent, in x, y, z order.

    For KITTI / camera-convention trajectories (y down, z forward) this is x-z, the ground plane; for
    z-up ground truth (TUM, EuRoC) it is usually x-y.
    """
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    extent = np.ptp(positions, axis=0) if len(positions) else np.zeros(3)
    a, b = sorted(int(i) for i in np.argsort(-extent, kind="stable")[:2])
    return a, b


def plot_trajectories(
    path_png: PathLike,
    gt: Trajectory | None,
    est: Trajectory,
    title: str = "",
    aligned: bool = True,
    *,
    metrics: "Metrics | None" = None,
) -> Path:
    """Top view of the ground truth and the estimate, saved as a PNG; returns its path.

    With ground truth, the estimate is drawn after Sim(3) alignment onto it (all its poses, moved by the
    alignment found on the matched ones) unless `aligned` is False, and the Sim(3) ATE RMSE is in the title.
    `metrics` (from `evaluate(est, gt)`) avoids evaluating twice; without it the plot evaluates with the
    default protocol. The view shows the two axes along which the ground truth (else the estimate) extends
    most, with equal aspect.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    path_png = Path(path_png)
    est_plot = est
    title_lines = [title] if title else []
    if gt is not None:
        if metrics is None:
            from dinovo_slam.evaluation import evaluate

            metrics = evaluate(est, gt)
        if aligned:
            from dinovo_slam.evaluation import apply_sim3

            est_plot = apply_sim3(est, metrics.alignment_sim3)
        title_lines.append(
            f"ATE RMSE {metrics.ate_rmse_m:.4f} m ({metrics.align}, {metrics.matched_poses} poses, "
            f"scale {metrics.scale:.4g})"
        )
    ref = gt if gt is not None and len(gt) else est_plot
    a, b = top_view_axes(ref.positions)

    fig = Figure(figsize=FIGURE_SIZE_IN, dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if gt is not None and len(gt):
        g = gt.positions
        ax.plot(g[:, a], g[:, b], "-", color="0.35", lw=2.5, alpha=0.7, label="ground truth")
        ax.plot(g[0, a], g[0, b], "o", color="0.35", ms=5)
    if len(est_plot):
        e = est_plot.positions
        label = "estimate (Sim(3) aligned)" if gt is not None and aligned else "estimate"
        ax.plot(e[:, a], e[:, b], "-", color="tab:blue", lw=1.2, label=label)
        ax.plot(e[0, a], e[0, b], "o", color="tab:blue", ms=5, label="start")
        ax.plot(e[-1, a], e[-1, b], "s", color="tab:blue", ms=5, label="end")
    ax.set_xlabel(f"{AXIS_NAMES[a]} [m]")
    ax.set_ylabel(f"{AXIS_NAMES[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.5, alpha=0.5)
    ax.legend(loc="best", fontsize="small")
    if title_lines:
        ax.set_title("\n".join(title_lines), fontsize="medium")
    fig.tight_layout()
    path_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path_png, format="png")
    return path_png
