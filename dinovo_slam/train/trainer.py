"""The training loop: AdamW with linear decay, gradient clipping, frozen parts, checkpoints that resume exactly.

One entry point for one process or several (`torchrun --nproc_per_node N -m dinovo_slam.cli train ...`):
with WORLD_SIZE > 1 in the environment the model is wrapped in DistributedDataParallel, every rank takes its
own share of the clips, and only rank 0 logs and writes checkpoints. Mixed precision (bfloat16 autocast) by
`train.dtype` (`autocast`; by default on CUDA only). A checkpoint holds model, optimiser, scheduler, step and every RNG state, written atomically, so an
interrupted run (Ctrl-C, a crash, a time limit) resumes where the last checkpoint left it, bit for bit on the CPU.
"""
from __future__ import annotations

import logging
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..config import TrainConfig
from ..errors import WeightsError
from ..hardware import uses_bfloat16

log = logging.getLogger("dinovo_slam.train")

TRAIN_CHECKPOINT_FORMAT = "dinovo-slam-train"
TRAIN_CHECKPOINT_VERSION = 1

# loss_fn(net, clip, step) -> (scalar loss, {name: float}) ; the model's own objective (losses.py)
LossFn = Callable[[nn.Module, Any, int], tuple[torch.Tensor, dict[str, float]]]


@dataclass
class Distributed:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @staticmethod
    def from_env() -> "Distributed":
        """torchrun sets RANK / WORLD_SIZE / LOCAL_RANK; without them this is a single process."""
        return Distributed(int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)),
                           int(os.environ.get("LOCAL_RANK", 0)))


def autocast(dtype: str, device: str):
    """The training forward's precision context: `train.dtype` on `device` (see uses_bfloat16)."""
    kind = "cuda" if str(device).startswith("cuda") else "cpu"
    return torch.autocast(kind, dtype=torch.bfloat16, enabled=uses_bfloat16(dtype, device))


def linear_decay(total_steps: int) -> Callable[[int], float]:
    """The paper's schedule: the learning rate falls linearly from its start value to 0 over the run."""
    return lambda step: max(0.0, 1.0 - step / float(total_steps))


def rng_state() -> dict[str, Any]:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


@dataclass
class TrainState:
    net: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    step: int = 0
    history: list[dict[str, float]] = field(default_factory=list)


def make_state(net: nn.Module, cfg: TrainConfig) -> TrainState:
    params = [p for p in net.parameters() if p.requires_grad]
    if not params:
        raise ValueError("the network has no trainable parameters")
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, linear_decay(cfg.steps))
    return TrainState(net, opt, sched)


def save_training_checkpoint(path: Path, state: TrainState, extra: dict[str, Any] | None = None) -> None:
    """Everything a resumed run needs; written to a temporary file first so a crash never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    net = state.net.module if hasattr(state.net, "module") else state.net
    payload = {"format": TRAIN_CHECKPOINT_FORMAT, "format_version": TRAIN_CHECKPOINT_VERSION,
               "step": state.step, "model": net.state_dict(), "optimizer": state.optimizer.state_dict(),
               "scheduler": state.scheduler.state_dict(), "rng": rng_state(), "history": state.history,
               "extra": extra or {}}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_training_checkpoint(path: Path, state: TrainState) -> dict[str, Any]:
    """Restore model, optimiser, scheduler, step and RNG from `path` into `state`; returns the payload's extra."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - truncated or foreign file
        raise WeightsError(f"{path}: not a readable training checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != TRAIN_CHECKPOINT_FORMAT:
        raise WeightsError(f"{path}: not a dinovo-slam training checkpoint (to start from model weights, give them "
                           "as frontend.learned.weights)")
    net = state.net.module if hasattr(state.net, "module") else state.net
    net.load_state_dict(payload["model"])
    state.optimizer.load_state_dict(payload["optimizer"])
    state.scheduler.load_state_dict(payload["scheduler"])
    state.step = int(payload["step"])
    state.history = list(payload.get("history", []))
    set_rng_state(payload["rng"])
    return payload.get("extra", {})


def clip_order(num_clips: int, seed: int, step: int, dist: Distributed) -> int:
    """The clip a rank trains on at `step`: a fresh permutation each epoch, a disjoint share per rank."""
    per_epoch = max(num_clips // dist.world_size, 1)
    epoch, k = divmod(step, per_epoch)
    perm = np.random.default_rng([seed, epoch]).permutation(num_clips)
    return int(perm[(k * dist.world_size + dist.rank) % num_clips])


def average_gradients(params: list[nn.Parameter], world_size: int) -> None:
    """Replace every rank's gradients by their mean over the ranks (what DDP's backward does).

    The objective calls the network's parts (`extract`, `update`) rather than the DDP wrapper's forward, so
    DDP's gradient hooks never fire; without this each rank would follow its own gradients. A parameter
    without a gradient on a rank counts as zero there; one without a gradient on every rank keeps none.
    """
    import torch.distributed as tdist

    if world_size <= 1:
        return
    have = torch.tensor([float(p.grad is not None) for p in params], device=params[0].device)
    tdist.all_reduce(have)
    for p, n in zip(params, have.tolist()):
        if n == 0:
            continue
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        tdist.all_reduce(p.grad)
        p.grad.div_(world_size)


def frozen_names(net: nn.Module, frozen_prefixes: dict[str, int], step: int) -> set[str]:
    """Parameters that stay fixed at `step`: those under a prefix whose freeze lasts beyond it."""
    return {n for n, _ in net.named_parameters()
            if any(n.startswith(prefix) and step < until for prefix, until in frozen_prefixes.items())}


def train_loop(state: TrainState, cfg: TrainConfig, dataset, loss_fn: LossFn, out_dir: Path, *,
               seed: int = 0, device: str = "cpu", frozen_prefixes: dict[str, int] | None = None,
               dist: Distributed | None = None, on_step: Callable[[int, dict[str, float]], None] | None = None,
               extra: dict[str, Any] | None = None, max_steps: int | None = None) -> TrainState:
    """Train from `state.step` to `cfg.steps` (or `max_steps` more); checkpoints every `cfg.checkpoint_every`.

    An interrupt (Ctrl-C) writes a checkpoint of the last finished step before it propagates.
    """
    dist = dist or Distributed()
    frozen_prefixes = frozen_prefixes or {}
    out_dir = Path(out_dir)
    last = cfg.steps if max_steps is None else min(cfg.steps, state.step + max_steps)
    base = state.net.module if hasattr(state.net, "module") else state.net
    t0, first = time.perf_counter(), state.step
    try:
        while state.step < last:
            step = state.step
            clip = dataset[clip_order(len(dataset), seed, step, dist)]
            state.net.train()
            with autocast(cfg.dtype, device):
                loss, parts = loss_fn(state.net, clip, step)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"training loss is {loss.item()} at step {step} ({clip.source})")
            state.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            frozen = frozen_names(base, frozen_prefixes, step)
            for name, p in base.named_parameters():
                if name in frozen:
                    p.grad = None  # AdamW skips parameters without a gradient: no update, no weight decay
            if dist.world_size > 1:
                average_gradients([p for p in base.parameters() if p.requires_grad], dist.world_size)
            torch.nn.utils.clip_grad_norm_([p for p in base.parameters() if p.grad is not None], cfg.grad_clip)
            state.optimizer.step()
            state.scheduler.step()
            state.step += 1
            record = {"step": state.step, "loss": float(loss.item()), "lr": state.scheduler.get_last_lr()[0], **parts}
            state.history.append(record)
            if dist.is_main:
                if on_step is not None:
                    rate = (state.step - first) / max(time.perf_counter() - t0, 1e-9)
                    on_step(state.step, {**record, "eta_s": (last - state.step) / max(rate, 1e-9)})
                if state.step % cfg.checkpoint_every == 0 or state.step == last:
                    save_training_checkpoint(out_dir / "last.pt", state, extra)
    except KeyboardInterrupt:
        if dist.is_main and state.step > first:
            log.warning("interrupted at step %d: writing %s", state.step, out_dir / "last.pt")
            save_training_checkpoint(out_dir / "last.pt", state, extra)
        raise
    return state
