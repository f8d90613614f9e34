"""`dinovo train` under torchrun with two CPU processes (gloo): one writer, disjoint clips, synchronised weights.

The run goes through the real entry point (`dinovo_slam.cli.main`, what `torchrun -m dinovo_slam.cli train`
runs); a small launcher written by the test only wraps a few functions to record, per rank, which clips it
trained on, what it wrote and its final parameters. The known answer for the weights is DDP's definition:
every step applies the mean of the two ranks' gradients (rank r on its own clip) to rank 0's initial network,
which the test recomputes in this process.
"""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from dinovo_slam.config import load_config
from dinovo_slam.train.trainer import Distributed, clip_order

WORLD = "driving_loop:30:11"  # 30 frames, clips of 4 with stride <= 2 (span 7): 24 clips
STEPS = 2
NPROC = 2
SETS = [f"train.synthetic=[{WORLD}]", "train.synthetic_size=[160,64]", "train.clip_length=4",
        "train.update_steps=3", "train.init_iterations=1", "train.patches_per_frame=12", "train.edge_radius=2",
        "train.init_frames=3",
        "train.freeze_prior_head_steps=100", "train.structure_only_steps=2", "train.checkpoint_every=1",
        "train.log_every=1", "train.tensorboard=false", "train.steps=100", "train.augment=false",
        "runtime.threads=1", "runtime.device=cpu"]

# Runs the CLI exactly as `torchrun -m dinovo_slam.cli` would, recording per rank what the test asserts on.
LAUNCHER = r'''
import os, sys
import torch
import dinovo_slam.synth
import dinovo_slam.train.run as run
import dinovo_slam.train.trainer as trainer

rank = int(os.environ["RANK"])
events = {"renders": [], "writes": []}
seen = {}

def _wrap(module, name, what):
    real = getattr(module, name)
    def wrapper(*args, **kwargs):
        events["writes"].append(what)
        return real(*args, **kwargs)
    setattr(module, name, wrapper)

_wrap(trainer, "save_training_checkpoint", "last.pt")
_wrap(run, "write_weights", "weights.pt")
_wrap(run, "save_config", "config.yaml")
_wrap(run, "_Logger", "train_log.jsonl")

_render = dinovo_slam.synth.render_world
def render_world(world, out_dir, *args, **kwargs):
    events["renders"].append(str(out_dir))
    return _render(world, out_dir, *args, **kwargs)
dinovo_slam.synth.render_world = render_world

class Recording:
    def __init__(self, ds):
        self.ds, self.clips = ds, []
    def __len__(self):
        return len(self.ds)
    def __getitem__(self, k):
        self.clips.append(int(k))
        return self.ds[k]

_train_loop = run.train_loop
def train_loop(state, cfg, dataset, *args, **kwargs):
    rec = Recording(dataset)
    try:
        return _train_loop(state, cfg, rec, *args, **kwargs)
    finally:
        seen["clips"], seen["num_clips"] = rec.clips, len(dataset)
        seen["dist"] = kwargs["dist"]
        seen["ddp"] = isinstance(state.net, torch.nn.parallel.DistributedDataParallel)
        net = state.net.module if hasattr(state.net, "module") else state.net
        seen["model"] = {k: v.detach().clone() for k, v in net.state_dict().items()}
run.train_loop = train_loop

def dump():
    d = seen.get("dist")
    torch.save({"rank": rank, "env_world_size": int(os.environ["WORLD_SIZE"]),
                "dist": None if d is None else (d.rank, d.world_size, d.local_rank), **events,
                **{k: v for k, v in seen.items() if k != "dist"}},
               os.path.join(os.environ["DINOVO_TEST_DUMP"], f"rank{rank}.pt"))

from dinovo_slam.cli import main
sys.argv[0] = "dinovo"
try:
    main()
finally:
    dump()
'''


def _gloo_unusable() -> str | None:
    """Why a 2-process gloo run cannot work here (None: it can)."""
    if importlib.util.find_spec("torch.distributed.run") is None:
        return "torchrun (torch.distributed.run) is not available"
    import torch.distributed as tdist

    if not tdist.is_available() or not tdist.is_gloo_available():
        return "torch.distributed with the gloo backend is not available"
    if tdist.is_initialized():
        return "a process group is already initialised in the test process"
    try:  # gloo built in is not enough: it must open its (loopback) transport
        tdist.init_process_group("gloo", store=tdist.HashStore(), rank=0, world_size=1)
        t = torch.ones(1)
        tdist.all_reduce(t)
    except Exception as exc:  # noqa: BLE001
        return f"gloo cannot start here ({type(exc).__name__}: {exc})"
    finally:
        if tdist.is_initialized():
            tdist.destroy_process_group()
    return None


def _reference(cfg, roots: list[Path], steps: int) -> dict[str, torch.Tensor]:
    """DDP's answer computed in one process: rank 0's initial net, each step the mean of both ranks' gradients."""
    from dinovo_slam.pipeline import seed_everything
    from dinovo_slam.train.clips import ClipDataset
    from dinovo_slam.train.objective import clip_loss
    from dinovo_slam.train.run import PRIOR_HEAD_PREFIX, build_training_net, objective_config
    from dinovo_slam.train.trainer import autocast, frozen_names, make_state

    t, seed = cfg.train, cfg.runtime.seed
    seed_everything(seed, cfg.runtime.threads)  # rank 0's seed: DDP broadcasts rank 0's initial weights
    net = build_training_net(cfg)
    state = make_state(net, t)
    dataset = ClipDataset(roots, clip_length=t.clip_length, seed=seed)
    obj = objective_config(cfg)
    named = [(n, p) for n, p in net.named_parameters() if p.requires_grad]
    net.train()
    for step in range(steps):
        grads = []
        for rank in range(NPROC):
            clip = dataset[clip_order(len(dataset), seed, step, Distributed(rank, NPROC))]
            with autocast(t.dtype, "cpu"):  # the trainer's precision (train_cpu: bfloat16)
                loss, _ = clip_loss(net, clip, step, obj, torch.Generator().manual_seed(seed * 1_000_003 + step))
            grads.append(torch.autograd.grad(loss, [p for _, p in named], allow_unused=True))
        frozen = frozen_names(net, {PRIOR_HEAD_PREFIX: t.freeze_prior_head_steps}, step)
        for (name, p), *gs in zip(named, *grads):
            have = [g for g in gs if g is not None]
            p.grad = None if name in frozen or not have else sum(have) / NPROC
        torch.nn.utils.clip_grad_norm_([p for p in net.parameters() if p.grad is not None], t.grad_clip)
        state.optimizer.step()
        state.scheduler.step()
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


def _model(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=False)["model"]


def test_clip_order_gives_each_rank_a_disjoint_share_of_every_epoch():
    for n in (24, 25, 7):
        for world in (1, 2, 3):
            per_epoch = n // world
            for epoch in range(3):
                steps = range(epoch * per_epoch, (epoch + 1) * per_epoch)
                shares = [[clip_order(n, 0, s, Distributed(r, world)) for s in steps] for r in range(world)]
                flat = [k for share in shares for k in share]
                assert len(set(flat)) == len(flat) == per_epoch * world, (n, world, epoch, shares)
                assert all(0 <= k < n for k in flat)
                if world == 1:  # one process: every epoch is a permutation of all clips
                    assert sorted(flat) == list(range(n))
    # the share depends on the rank, not only on the step
    assert clip_order(24, 0, 0, Distributed(0, 2)) != clip_order(24, 0, 0, Distributed(1, 2))


def test_distributed_reads_torchrun_environment(monkeypatch):
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(k, raising=False)
    assert Distributed.from_env() == Distributed(0, 1, 0) and Distributed.from_env().is_main
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    d = Distributed.from_env()
    assert (d.rank, d.world_size, d.local_rank, d.is_main) == (1, 2, 1, False)


@pytest.mark.slow
def test_torchrun_two_cpu_processes_train_like_ddp(tmp_path):
    why = _gloo_unusable()
    if why is not None:
        pytest.skip(why)
    launcher = tmp_path / "launch_dinovo.py"
    launcher.write_text(LAUNCHER)
    dump, out = tmp_path / "dump", tmp_path / "run" / "out"
    dump.mkdir()
    env = {k: v for k, v in os.environ.items()
           if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", DINOVO_TEST_DUMP=str(dump))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(NPROC),
           str(launcher), "train", "--config", "train_cpu", "--out", str(out), "--steps", str(STEPS),
           *[a for s in SETS for a in ("--set", s)]]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    wall = time.perf_counter() - t0
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-4000:])
    assert wall < 240, wall
    assert f"trained to step {STEPS}" in proc.stdout

    ranks = [torch.load(dump / f"rank{r}.pt", map_location="cpu", weights_only=False) for r in range(NPROC)]
    for r, d in enumerate(ranks):
        assert d["rank"] == r and d["env_world_size"] == NPROC
        assert d["dist"] == (r, NPROC, r) and d["ddp"]  # the trainer saw the world and wrapped the net in DDP
    # only rank 0 writes: checkpoints (one per step with checkpoint_every=1), weights, config, log
    assert ranks[0]["writes"] == ["config.yaml", "train_log.jsonl", *["last.pt"] * STEPS, "weights.pt"]
    assert all(d["writes"] == [] for d in ranks[1:])
    assert sorted(p.name for p in out.iterdir()) == ["config.yaml", "last.pt", "train_log.jsonl", "weights.pt"]
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == list(range(1, STEPS + 1))  # one writer: no line twice
    assert all(r["world_size"] == NPROC for r in log)
    assert all(torch.isfinite(torch.tensor(r["loss"])) for r in log)
    # the shared synthetic cache is rendered once, by rank 0, never concurrently into the same folder
    assert len(ranks[0]["renders"]) == 1 and all(d["renders"] == [] for d in ranks[1:])

    # disjoint clips: rank r trains on clip_order(.., rank r) each step, no clip on two ranks
    n = ranks[0]["num_clips"]
    assert n == 24 and all(d["num_clips"] == n for d in ranks)
    cfg = load_config("train_cpu", SETS)
    for r, d in enumerate(ranks):
        assert d["clips"] == [clip_order(n, cfg.runtime.seed, s, Distributed(r, NPROC)) for s in range(STEPS)]
    used = [k for d in ranks for k in d["clips"]]
    assert len(set(used)) == len(used) == NPROC * STEPS

    # DDP: identical parameters on every rank, and rank 0's files hold them
    final = ranks[0]["model"]
    for d in ranks[1:]:
        assert d["model"].keys() == final.keys()
        differ = [k for k in final if not torch.equal(final[k], d["model"][k])]
        assert not differ, f"{len(differ)} of {len(final)} tensors differ between ranks, e.g. {differ[:3]}"
    for f in ("weights.pt", "last.pt"):
        saved = _model(out / f)
        assert saved.keys() == final.keys() and all(torch.equal(saved[k], final[k]) for k in final), f
    assert torch.load(out / "last.pt", map_location="cpu", weights_only=False)["step"] == STEPS

    # the known answer: mean of both ranks' gradients applied to rank 0's initial network
    from dinovo_slam.train.run import synthetic_sequences

    roots = synthetic_sequences(cfg.train.synthetic, out.parent / "synthetic-cache", cfg.train.synthetic_size)
    assert ranks[0]["renders"] == [str(roots[0].parent.parent)]  # the run's render, reused here
    ref = _reference(cfg, roots, STEPS)
    assert ref.keys() == final.keys()
    init = _initial(cfg)
    assert any(not torch.equal(ref[k], init[k]) for k in ref if k.startswith("update."))  # it did train
    lr = cfg.train.lr
    for k in ref:
        # the same arithmetic (measured: bit-identical); ranks following their own gradients are ~4*lr off
        assert torch.allclose(final[k], ref[k], rtol=1e-5, atol=lr * 1e-3), \
            (k, float((final[k] - ref[k]).abs().max()))


def _initial(cfg) -> dict[str, torch.Tensor]:
    from dinovo_slam.pipeline import seed_everything
    from dinovo_slam.train.run import build_training_net

    seed_everything(cfg.runtime.seed, cfg.runtime.threads)
    return build_training_net(cfg).state_dict()
