"""`dinovo train` on a tiny synthetic world: finite, decreasing loss, frozen parts fixed, exact resume."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dinovo_slam.config import load_config
from dinovo_slam.errors import ConfigError, WeightsError
from dinovo_slam.train.run import run_training, synthetic_sequences

TINY = ["train.synthetic=[driving_loop:60:5]", "train.synthetic_size=[160,64]", "train.clip_length=4",
        "train.update_steps=3", "train.init_iterations=1", "train.patches_per_frame=12", "train.edge_radius=2",
        "train.init_frames=3",
        "train.freeze_prior_head_steps=100", "train.structure_only_steps=2", "train.checkpoint_every=2",
        "train.log_every=1", "train.tensorboard=false", "train.steps=100", "train.augment=false",
        "runtime.threads=1", "runtime.device=cpu"]


def _cfg(*extra: str):
    return load_config("train_cpu", [*TINY, *extra])


def _state(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=False)["model"]


def test_training_steps_are_finite_keep_frozen_parts_and_resume_exactly(tmp_path):
    cfg = _cfg("train.freeze_backbone=true")
    full = run_training(cfg, tmp_path / "full", max_steps=4)
    assert full.steps == 4
    log = [json.loads(l) for l in (tmp_path / "full" / "train_log.jsonl").read_text().splitlines()]
    assert len(log) == 4 and all(torch.isfinite(torch.tensor(r["loss"])) for r in log)
    assert log[0]["pose"] == 0.0 and log[-1]["pose"] > 0.0  # structure-only first, then poses too

    # the same run interrupted after 2 steps, resumed (a fresh process state) for 2 more
    part = run_training(_cfg("train.freeze_backbone=true"), tmp_path / "part", max_steps=2)
    assert part.steps == 2
    torch.manual_seed(999)  # whatever the process did in between must not matter
    resumed = run_training(_cfg("train.freeze_backbone=true"), tmp_path / "part", max_steps=2)
    assert resumed.steps == 4
    log2 = [json.loads(l) for l in (tmp_path / "part" / "train_log.jsonl").read_text().splitlines()]
    assert [r["loss"] for r in log2] == [r["loss"] for r in log]  # bit for bit
    a, b = _state(tmp_path / "full" / "last.pt"), _state(tmp_path / "part" / "last.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    # frozen: the backbone always, the prior-weight head for its first freeze_prior_head_steps
    from dinovo_slam.frontend.weights import load_net

    net = load_net(tmp_path / "full" / "weights.pt", "dinovo")  # the exported weights load for tracking
    assert net.net_config.backbone == "tiny"
    changed = {k for k in a if not torch.equal(a[k], _initial_state(cfg)[k])}
    assert not any(k.startswith("extractor.pretrained.") for k in changed)
    assert not any(k.startswith("extractor.prior_head.") for k in changed)
    assert any(k.startswith("update.") for k in changed) and any(k.startswith("extractor.match_head.") for k in changed)


def _initial_state(cfg) -> dict[str, torch.Tensor]:
    """The network run_training starts from (same seed, same construction order)."""
    from dinovo_slam.pipeline import seed_everything
    from dinovo_slam.train.run import build_training_net

    seed_everything(cfg.runtime.seed, cfg.runtime.threads)
    return build_training_net(cfg).state_dict()


def test_training_loss_decreases_on_a_small_clip(tmp_path):
    """A few steps on one clip with ground-truth poses (structure only): the flow loss comes down."""
    from dinovo_slam.train.clips import ClipDataset
    from dinovo_slam.train.objective import ObjectiveConfig, clip_loss
    from dinovo_slam.frontend.weights import build_net

    seq = synthetic_sequences(["driving_loop:150:3"], tmp_path / "cache", (256, 96))[0]
    clip = ClipDataset([seq], clip_length=4, seed=0)[0]
    torch.manual_seed(0)
    net = build_net("dinovo", {"backbone": "tiny"})
    obj = ObjectiveConfig(patches_per_frame=16, edge_radius=2, init_frames=3, init_iterations=1, iterations=3,
                          structure_only_steps=10**6)
    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=3e-4)
    losses = []
    for step in range(STEPS_DECREASE):
        loss, parts = clip_loss(net, clip, step, obj, torch.Generator().manual_seed(0))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert all(torch.isfinite(torch.tensor(losses)))
    # the unrolled BA makes single steps noisy; over the run the loss falls clearly (measured: 1.17 -> 0.74)
    assert sum(losses[-4:]) / 4 < 0.8 * sum(losses[:3]) / 3, losses


STEPS_DECREASE = 16


def test_bad_training_input_fails_clearly(tmp_path):
    with pytest.raises(ConfigError, match="WORLD:FRAMES:SEED"):
        synthetic_sequences(["driving_loop"], tmp_path, (160, 64))
    with pytest.raises(ConfigError, match="unknown synthetic world"):
        synthetic_sequences(["moon:10:0"], tmp_path, (160, 64))
    cfg = load_config("train_cpu", ["train.synthetic=[]", "train.data=[]"])
    from dinovo_slam.errors import DatasetError

    with pytest.raises(DatasetError, match="no training data"):
        run_training(cfg, tmp_path / "none", max_steps=1)
    bad = tmp_path / "bad" / "last.pt"
    bad.parent.mkdir()
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match="not a readable training checkpoint"):
        run_training(_cfg(), tmp_path / "bad", max_steps=1)


def test_train_command_line(tmp_path):
    out = tmp_path / "cli"
    proc = subprocess.run([sys.executable, "-m", "dinovo_slam.cli", "train", "-c", "train_cpu", "--out", str(out),
                           "--steps", "1", *[a for s in TINY for a in ("--set", s)]],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "trained to step 1" in proc.stdout and (out / "weights.pt").is_file() and (out / "config.yaml").is_file()


def test_bfloat16_training_steps_on_the_cpu_run_the_networks_in_bfloat16(tmp_path):
    """train.dtype=bfloat16: the networks' products run in bfloat16 on the CPU too (the geometry stays
    float64), the steps stay finite, and auto keeps a CPU without native bfloat16 in float32."""
    from dinovo_slam.hardware import cpu_has_native_bf16
    from dinovo_slam.train.trainer import autocast

    with autocast("bfloat16", "cpu"):
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.bfloat16
        assert (torch.ones(2, 2, dtype=torch.float64) @ torch.ones(2, 2, dtype=torch.float64)).dtype == torch.float64
    with autocast("auto", "cpu"):
        want = torch.bfloat16 if cpu_has_native_bf16() else torch.float32
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == want
    result = run_training(_cfg("train.dtype=bfloat16"), tmp_path / "bf16", max_steps=3)
    log = [json.loads(l) for l in (tmp_path / "bf16" / "train_log.jsonl").read_text().splitlines()]
    assert result.steps == 3 and all(torch.isfinite(torch.tensor(r["loss"])) for r in log)


def test_training_continues_from_a_checkpoint_of_its_own_preset(tmp_path):
    """A later session continues train_cpu from the weights an earlier one wrote (train.init_weights), with
    the preset's own architecture keys; a different architecture is refused by name."""
    run_training(_cfg(), tmp_path / "first", max_steps=2)
    weights = tmp_path / "first" / "weights.pt"
    more = run_training(_cfg(f"train.init_weights={weights}"), tmp_path / "second", max_steps=2)
    assert more.steps == 2
    with pytest.raises(ConfigError, match="train.match_dim=64"):
        run_training(_cfg(f"train.init_weights={weights}", "train.match_dim=64"), tmp_path / "third", max_steps=1)
