"""The learning ladder: evidence that training makes the learned frontend work, one rung at a time.

1. Overfit: trained on one clip, the update operator's flow error on that clip falls (`overfit`).
2. Generalise: on clips never trained on, a trained network's flow error is below an untrained one's, and its
   confidence weights rank the edges: low weight where the true error is large (`flow_report`).
3. Track: a shipped checkpoint tracks unseen drives (`dinovo run`, benchmarks/learning_ladder.py).

The flow error is the objective's own measurement (`train.objective.IterationTrace`): the end-point error of
the predicted correspondences (reprojection + the update operator's delta) against the correspondences that
ground-truth poses and depth induce, per unrolled iteration, in 1/4-resolution pixels. Every measurement uses
a fixed patch draw (`seed`) and the poses-free phase of the objective, so numbers are comparable across
networks and steps.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..config import Config
from .clips import Clip, ClipDataset
from .objective import IterationTrace, ObjectiveConfig, clip_loss
from .run import synthetic_sequences
from .trainer import autocast

MEASURE_STEP = 10**9  # a step beyond any structure-only phase: poses are estimated, not given

# The smallest configuration (overrides of `-c train_cpu`): 160x64 images (a 40x16 feature map), 5-frame clips,
# 16 patches a frame, 8 update iterations (4 on the first 3 frames), 16 matching / 64 context channels; and
# the clip the first rung overfits (clip 10 of a 60-frame drive).
SMALLEST = ["train.synthetic=[driving_loop:60:5]", "train.synthetic_size=[160,64]", "train.clip_length=5",
            "train.update_steps=8", "train.init_iterations=4", "train.patches_per_frame=16",
            "train.edge_radius=2", "train.init_frames=3", "train.match_dim=16", "train.context_dim=64",
            "runtime.device=cpu"]
SMALLEST_CLIP = 10


def smallest_clip(cfg: Config, cache: Path) -> Clip:
    """The clip the first rung overfits, for `cfg` loaded with `SMALLEST` (its drive rendered into `cache`)."""
    roots = synthetic_sequences(cfg.train.synthetic, cache, cfg.train.synthetic_size)
    return ClipDataset(roots, clip_length=cfg.train.clip_length, augmentation=None, seed=0)[SMALLEST_CLIP]


def flow_trace(net: nn.Module, clip: Clip, obj: ObjectiveConfig, seed: int = 0) -> list[IterationTrace]:
    """One unrolled pass of the objective on `clip` without gradients: what each iteration measured (poses
    estimated, unless `obj.structure_only_steps` says every step is structure-only)."""
    trace: list[IterationTrace] = []
    was_training = net.training
    net.eval()
    try:
        with torch.no_grad():
            clip_loss(net, clip, MEASURE_STEP, obj, torch.Generator().manual_seed(seed), trace=trace)
    finally:
        net.train(was_training)
    return trace


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Rank correlation of two samples (average ranks for ties); NaN for fewer than 3 pairs."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 3 or a.size != b.size:
        return float("nan")

    def ranks(x: np.ndarray) -> np.ndarray:
        order = np.argsort(x, kind="stable")
        r = np.empty(x.size)
        r[order] = np.arange(x.size)
        _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
        sums = np.bincount(inv, weights=r)
        return (sums / counts)[inv]

    ra, rb = ranks(a), ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    den = float(np.sqrt((ra * ra).sum() * (rb * rb).sum()))
    return float((ra * rb).sum() / den) if den > 0 else float("nan")


@dataclass
class FlowReport:
    """Flow error of one network over clips: per iteration (mean over clips), and how its weights rank edges."""
    start_epe_per_iteration: list[float]  # before each update: what the update operator had to correct
    epe_per_iteration: list[float]
    reprojection_epe_per_iteration: list[float]
    final_epe: float
    final_median: float
    weight_error_spearman: float  # last iteration, all clips' edges pooled: negative = low weight on bad edges
    edges: int

    def as_dict(self) -> dict:
        return {"start_epe_per_iteration": [round(x, 4) for x in self.start_epe_per_iteration],
                "epe_per_iteration": [round(x, 4) for x in self.epe_per_iteration],
                "reprojection_epe_per_iteration": [round(x, 4) for x in self.reprojection_epe_per_iteration],
                "final_epe": round(self.final_epe, 4), "final_median": round(self.final_median, 4),
                "weight_error_spearman": round(self.weight_error_spearman, 4),
                "edges": self.edges}


def flow_report(net: nn.Module, clips: Sequence[Clip], obj: ObjectiveConfig, seed: int = 0) -> FlowReport:
    traces = [flow_trace(net, c, obj, seed + k) for k, c in enumerate(clips)]
    if not traces or not traces[0]:
        raise ValueError("flow_report needs at least one clip and one update iteration")
    its = len(traces[0])
    start = [float(np.nanmean([t[k].start_epe_px for t in traces])) for k in range(its)]
    epe = [float(np.nanmean([t[k].target_epe_px for t in traces])) for k in range(its)]
    rep = [float(np.nanmean([t[k].reprojection_epe_px for t in traces])) for k in range(its)]
    w = np.concatenate([t[-1].weight.numpy() for t in traces])
    e = np.concatenate([t[-1].error.numpy() for t in traces])
    return FlowReport(start, epe, rep, epe[-1], float(np.median(e)), spearman(w, e), int(w.size))


@dataclass
class OverfitResult:
    steps: int
    wall_s: float
    start: FlowReport
    end: FlowReport
    history: list[dict] = field(default_factory=list)  # {"step", "loss", "final_epe"} every `every` steps

    @property
    def reduction(self) -> float:
        """How many times smaller the final-iteration flow error became (start / end)."""
        return self.start.final_epe / max(self.end.final_epe, 1e-9)

    def as_dict(self) -> dict:
        return {"steps": self.steps, "wall_s": round(self.wall_s, 1), "reduction": round(self.reduction, 3),
                "start": self.start.as_dict(), "end": self.end.as_dict(), "history": self.history}


def overfit(net: nn.Module, clip: Clip, obj: ObjectiveConfig, steps: int, lr: float = 1e-3,
            grad_clip: float = 10.0, every: int = 25, seed: int = 0, ground_truth_poses: bool = False,
            on_measure: Callable[[dict], None] | None = None, dtype: str = "float32") -> OverfitResult:
    """Train `net` on the single `clip` for `steps` steps (AdamW, `lr` falling linearly to a tenth, a fresh
    patch draw per step) and measure its flow error on that clip (fixed draw `seed`) before, every `every`
    steps and after. `ground_truth_poses`: every pose is given (the objective's structure-only phase), so the
    flow error measures the update operator and the depths alone. `dtype`: the training steps' precision
    (`train.dtype`); the measurements are float32."""
    obj = replace(obj, structure_only_steps=MEASURE_STEP + 1 if ground_truth_poses else 0)
    params = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 1.0 - 0.9 * k / max(steps, 1))
    start = flow_report(net, [clip], obj, seed)
    history = [{"step": 0, "final_epe": round(start.final_epe, 4), "final_median": round(start.final_median, 4)}]
    t0 = time.perf_counter()
    net.train()
    for k in range(steps):
        with autocast(dtype, "cpu"):
            loss, _ = clip_loss(net, clip, MEASURE_STEP, obj, torch.Generator().manual_seed(seed + 1 + k))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
        opt.step()
        sched.step()
        if (k + 1) % every == 0 and k + 1 < steps:
            rep = flow_report(net, [clip], obj, seed)
            rec = {"step": k + 1, "loss": round(float(loss.detach()), 4), "final_epe": round(rep.final_epe, 4),
                   "final_median": round(rep.final_median, 4)}
            history.append(rec)
            if on_measure is not None:
                on_measure(rec)
    wall = time.perf_counter() - t0
    end = flow_report(net, [clip], obj, seed)
    history.append({"step": steps, "final_epe": round(end.final_epe, 4), "final_median": round(end.final_median, 4)})
    return OverfitResult(steps, wall, start, end, history)


def along_flow_bias(final: np.ndarray) -> dict:
    """How each edge's last measurement errs along its true flow (rows: error x, y, true flow x, y; 1/4 px;
    optionally a fifth column, the edge's weight, for the mean the bundle adjustment sees).

    A measurement that falls short of the true flow by a fixed fraction makes every new frame's motion
    that much too short: monocular scale shrinks by about that fraction a frame. Edges whose error is over
    5 px (lost) or whose flow is under 0.5 px (no direction) are left out.
    """
    error, flow = final[:, :2], final[:, 2:4]
    size = np.linalg.norm(flow, axis=1)
    keep = (np.linalg.norm(error, axis=1) < 5.0) & (size > 0.5)
    unit = flow[keep] / size[keep, None]
    along = (error[keep] * unit).sum(1)
    across = error[keep, 1] * unit[:, 0] - error[keep, 0] * unit[:, 1]
    rel = along / size[keep]
    r = lambda x: round(float(x), 4)  # noqa: E731
    by_size = {f"{lo}-{hi}": {"edges": int(s.sum()), "along_mean": r(along[s].mean()),
                              "along_relative_mean": r(rel[s].mean())}
               for lo, hi in ((0.5, 2), (2, 5), (5, 10), (10, 1000)) for s in [(size[keep] >= lo) & (size[keep] < hi)]
               if s.any()}
    out = {"edges": int(keep.sum()), "along_relative_mean": r(rel.mean()), "along_relative_median": r(np.median(rel)),
            "along_abs_median": r(np.median(np.abs(along))), "across_abs_median": r(np.median(np.abs(across))),
            "by_flow_size": by_size}
    if final.shape[1] > 4:
        w = final[keep, 4]
        out["along_relative_weighted_mean"] = r((w * rel).sum() / max(w.sum(), 1e-12))
    return out
