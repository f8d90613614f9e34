"""`dinovo train --config FILE`: build the network and the clips, train, write checkpoints and the final weights.

Output folder (`train.out`): `last.pt` (training state, resumable), `weights.pt` (the network in the frontend's
checkpoint format, loadable with `--weights`), `train_log.jsonl` (one line per logged step), `config.yaml`
and TensorBoard events when tensorboard is installed. Several GPUs: `torchrun --nproc_per_node N -m
dinovo_slam.cli train --config FILE` (same entry point; rank 0 writes).
"""
from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..config import Config, TrainConfig, save_config
from ..errors import ConfigError
from .augment import Augmentation
from .clips import ClipDataset
from .objective import ObjectiveConfig, clip_loss
from .trainer import Distributed, load_training_checkpoint, make_state, train_loop

log = logging.getLogger("dinovo_slam.train")

PRIOR_HEAD_PREFIX = "extractor.prior_head."


@dataclass
class TrainResult:
    out_dir: Path
    steps: int
    wall_s: float
    final: dict[str, float]


def synthetic_sequences(specs: list[str], cache: Path, size: tuple[int, int]) -> list[Path]:
    """Render `WORLD:FRAMES:SEED` specs into `cache` once (a finished render is reused)."""
    from ..synth import render_world

    out = []
    for spec in specs:
        parts = spec.split(":")
        if len(parts) != 3 or not parts[1].isdigit() or not parts[2].isdigit():
            raise ConfigError(f"train.synthetic entry {spec!r} must look like WORLD:FRAMES:SEED "
                              "(e.g. driving_loop:300:11)")
        world, frames, seed = parts[0], int(parts[1]), int(parts[2])
        root = cache / f"{world}-{frames}-s{seed}-{size[0]}x{size[1]}"
        seq = root / "sequences" / "00"
        if not (root / "world.json").is_file() or not (seq / "times.txt").is_file():
            try:
                seq = render_world(world, root, frames=frames, seed=seed, width=size[0], height=size[1])
            except ValueError as exc:
                raise ConfigError(f"train.synthetic entry {spec!r}: {exc}") from None
        out.append(seq)
    return out


def objective_config(cfg: Config) -> ObjectiveConfig:
    t = cfg.train
    return ObjectiveConfig(patches_per_frame=t.patches_per_frame, selector_cell=cfg.frontend.selector_cell,
                           edge_radius=t.edge_radius, init_frames=min(t.init_frames, t.clip_length),
                           init_iterations=t.init_iterations,
                           iterations=t.update_steps, ba_iters=cfg.frontend.ba_iters, pose_weight=t.pose_weight,
                           flow_weight=t.flow_weight, prior_weight_weight=t.prior_weight_weight,
                           depth_weight=t.depth_weight, match_weight=t.match_weight, join_pose=t.join_pose,
                           join_damping=cfg.frontend.motion_damping,
                           structure_only_steps=t.structure_only_steps)


def training_architecture(t: TrainConfig, channels: bool = True) -> dict[str, Any]:
    """The NetConfig overrides of a network trained from scratch; `channels=False`: the architecture's own
    matching and context channels (what train.match_dim / train.context_dim replace)."""
    arch: dict[str, Any] = {"backbone": t.backbone, "freeze_backbone": t.freeze_backbone}
    if channels:
        arch.update({k: v for k, v in (("match_dim", t.match_dim), ("context_dim", t.context_dim),
                                       ("vit_patch", t.vit_patch), ("image_skip", t.image_skip))
                     if v is not None})
    return arch


def build_training_net(cfg: Config):
    from ..frontend.weights import build_net, load_net

    t = cfg.train
    if t.init_weights:
        net = load_net(t.init_weights, "dinovo", allow_untrained=True)
        # the checkpoint carries its architecture: the preset's from-scratch shape may name it again (train_cpu
        # continued from its own weights), but not a different one
        have = {"match_dim": net.net_config.match_dim, "context_dim": net.net_config.context_dim,
                "vit_patch": net.net_config.vit_patch}
        differ = [f"train.{k}={getattr(t, k)} (the checkpoint has {v})" for k, v in have.items()
                  if getattr(t, k) is not None and getattr(t, k) != v]
        if differ:
            raise ConfigError(f"{t.init_weights} carries its own architecture: {', '.join(differ)}; leave them "
                              "null or equal to the checkpoint's")
        if t.image_skip and not net.net_config.image_skip:
            net = _with_image_stem(net, t.image_skip)
        elif t.image_skip is not None and t.image_skip != net.net_config.image_skip:
            raise ConfigError(f"{t.init_weights} has an image stem of {net.net_config.image_skip} channels; "
                              f"train.image_skip={t.image_skip} cannot change it (leave it null)")
        log.info("starting from %s", t.init_weights)
    else:
        net = build_net("dinovo", training_architecture(t))
        # the inverse depth head ends in a ReLU; at random initialisation its output was 0 at every pixel (a
        # dead ReLU has no gradient, so the depth loss could never start): a positive bias lets it learn
        torch.nn.init.constant_(net.extractor.depth_head.output_conv2[2].bias, 1.0)
        if t.backbone == "vits14":
            log.warning("training the ViT-S network from random weights; the paper starts from Depth Anything v2 "
                        "(train.init_weights=depth_anything_v2_vits.pth)")
    return net


def _with_image_stem(net, channels: int):
    """The checkpoint's network with an image stem added: its projections start at zero, so the network
    computes what the checkpoint did until training moves them."""
    from dataclasses import replace

    from ..frontend.weights import build_net

    grown = build_net("dinovo", replace(net.net_config, image_skip=channels).to_dict())
    missing, unexpected = grown.load_state_dict(net.state_dict(), strict=False)
    if unexpected or any(not k.startswith("extractor.image_stem.") for k in missing):
        raise ConfigError(f"cannot add an image stem: unexpected keys {unexpected[:3]}, missing {missing[:3]}")
    log.info("added an image stem of %d channels to the checkpoint's network", channels)
    return grown


class _Logger:
    """Console (with ETA), a JSON-lines log and TensorBoard (when installed)."""

    def __init__(self, out_dir: Path, total: int, use_tensorboard: bool, every: int, world_size: int = 1) -> None:
        self.every, self.total, self.world_size = every, total, world_size
        self.file = open(out_dir / "train_log.jsonl", "a")
        self.tb = None
        if use_tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(out_dir / "tensorboard"))
            except Exception:  # noqa: BLE001 - tensorboard not installed: console and JSON only
                log.info("tensorboard not installed: logging to the console and train_log.jsonl only")

    def __call__(self, step: int, rec: dict[str, float]) -> None:
        if step % self.every and step != self.total:
            return
        self.file.write(json.dumps({**rec, "world_size": self.world_size}) + "\n")  # processes training
        self.file.flush()
        if self.tb is not None:
            for k, v in rec.items():
                if k not in ("step", "eta_s"):
                    self.tb.add_scalar(k, v, step)
        eta = rec.get("eta_s", 0.0)
        print(f"step {step}/{self.total}  loss {rec['loss']:.4f}  pose {rec.get('pose', 0):.4f}  "
              f"flow {rec.get('flow', 0):.3f}  pw {rec.get('prior_weight', 0):.4f}  lr {rec['lr']:.2e}  "
              f"eta {eta / 60:.1f} min", flush=True)

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


def run_training(cfg: Config, out: Path | None = None, resume: Path | None = None,
                 max_steps: int | None = None) -> TrainResult:
    t = cfg.train
    dist = Distributed.from_env()
    device = "cuda" if torch.cuda.is_available() and cfg.runtime.device != "cpu" else "cpu"
    if dist.world_size > 1:
        import torch.distributed as tdist

        tdist.init_process_group("nccl" if device == "cuda" else "gloo")
        if device == "cuda":
            torch.cuda.set_device(dist.local_rank)
            device = f"cuda:{dist.local_rank}"
    from ..pipeline import seed_everything

    seed_everything(cfg.runtime.seed + dist.rank, cfg.runtime.threads)
    out_dir = Path(out or t.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    roots = [Path(p) for p in t.data]
    if dist.world_size > 1 and not dist.is_main:
        tdist.barrier()  # rank 0 renders the shared synthetic cache alone; the others then reuse its renders
    roots += synthetic_sequences(t.synthetic, out_dir.parent / "synthetic-cache", t.synthetic_size)
    if dist.world_size > 1 and dist.is_main:
        tdist.barrier()
    aug = Augmentation(crop=t.crop) if t.augment else None
    dataset = ClipDataset(roots, clip_length=t.clip_length, augmentation=aug, seed=cfg.runtime.seed)
    net = build_training_net(cfg).to(device)
    trained = net
    if dist.world_size > 1:
        trained = torch.nn.parallel.DistributedDataParallel(net, device_ids=[dist.local_rank] if "cuda" in device
                                                            else None, find_unused_parameters=True)
    state = make_state(trained, t)
    resume = resume or (out_dir / "last.pt" if (out_dir / "last.pt").is_file() else None)
    if resume is not None:
        load_training_checkpoint(resume, state)
        log.info("resumed from %s at step %d", resume, state.step)
    if dist.is_main:
        save_config(cfg, out_dir / "config.yaml")
    obj = objective_config(cfg)
    seed = cfg.runtime.seed

    def loss_fn(model, clip, step: int):
        g = torch.Generator().manual_seed(seed * 1_000_003 + step)  # patch choice depends on the step only
        return clip_loss(model, clip, step, obj, g)

    last_step = t.steps if max_steps is None else min(t.steps, state.step + max_steps)
    logger = (_Logger(out_dir, last_step, t.tensorboard and dist.is_main, t.log_every, dist.world_size)
              if dist.is_main else None)
    extra: dict[str, Any] = {"config": cfg.model_dump(mode="json")}
    t0 = time.perf_counter()
    try:
        train_loop(state, t, dataset, loss_fn, out_dir, seed=seed, device=device,
                   frozen_prefixes={PRIOR_HEAD_PREFIX: t.freeze_prior_head_steps}, dist=dist,
                   on_step=logger, extra=extra, max_steps=max_steps)
    finally:
        if logger is not None:
            logger.close()
        if dist.is_main and state.step > 0:
            write_weights(net, out_dir / "weights.pt", state.step, time.perf_counter() - t0, cfg)
        if dist.world_size > 1:
            tdist.destroy_process_group()  # torchrun's processes leave cleanly (no leaked gloo/nccl groups)
    final = state.history[-1] if state.history else {}
    return TrainResult(out_dir, state.step, time.perf_counter() - t0, final)


def write_weights(net, path: Path, step: int, wall_s: float, cfg: Config) -> None:
    """The network in the frontend's checkpoint format, with how it was made."""
    from ..frontend.weights import save_checkpoint

    extra = {"step": step, "wall_s": round(wall_s, 1), "seed": cfg.runtime.seed,
             "train": cfg.train.model_dump(mode="json"), "host": os.uname().nodename}
    save_checkpoint(path, net, extra=extra, trained_for_tracking=True)
