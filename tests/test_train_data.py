"""Training data and the training loop's machinery, on a small synthetic world with known geometry."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from dinovo_slam.config import TrainConfig
from dinovo_slam.errors import DatasetError, WeightsError
from dinovo_slam.train.augment import Augmentation
from dinovo_slam.train.clips import ClipDataset
from dinovo_slam.train.flow_gt import induced_flow
from dinovo_slam.train.trainer import (Distributed, clip_order, load_training_checkpoint, make_state,
                                       save_training_checkpoint, train_loop)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    from dinovo_slam.synth import render_world

    return render_world("driving_loop", tmp_path_factory.mktemp("train_world"), frames=40, seed=3,
                        width=256, height=96)


def test_clips_carry_images_poses_depth_and_matching_intrinsics(world):
    ds = ClipDataset([world], clip_length=5, seed=1)
    assert len(ds) > 0
    clip = ds[0]
    assert clip.images.shape == (5, 3, 96, 256) and clip.depths.shape == (5, 96, 256)
    assert clip.poses_wc.shape == (5, 4, 4) and clip.intrinsics.shape == (4,)
    assert float(clip.images.max()) <= 255 and float((clip.depths > 0).float().mean()) > 0.5
    ids = ds.frame_indices(0)
    assert all(1 <= b - a <= 2 for a, b in zip(ids, ids[1:]))
    assert ds.frame_indices(3) == ClipDataset([world], clip_length=5, seed=1).frame_indices(3)  # seeded


def test_induced_flow_lands_on_the_same_surface(world):
    """Ground-truth depth + poses carry pixels of frame i onto frame j's surface (most pixels agree in depth)."""
    clip = ClipDataset([world], clip_length=3, seed=0)[0]
    H, W = clip.depths.shape[1:]
    v, u = torch.meshgrid(torch.arange(4, H - 4, 6.0), torch.arange(4, W - 4, 6.0), indexing="ij")
    xy = torch.stack([u.flatten(), v.flatten()], -1)
    d = clip.depths[0][xy[:, 1].long(), xy[:, 0].long()]
    T = clip.poses_wc.double()
    K = clip.intrinsics.double()
    uv, valid = induced_flow(xy.double(), d.double(), T[0], T[1], K, depth_j=clip.depths[1].double(),
                             occlusion_tol=0.05)
    uv_all, ok = induced_flow(xy.double(), d.double(), T[0], T[1], K)
    u, v = uv_all[:, 0].round(), uv_all[:, 1].round()
    inside = ok & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    assert inside.sum() > 100
    # of the pixels that stay in view, nearly all land where frame j's own depth map sees the same surface
    assert valid.sum() >= 0.9 * inside.sum(), (int(valid.sum()), int(inside.sum()))
    assert not (valid & ~inside).any()
    # a wrong motion (frame i's pose used for a different frame) breaks the agreement
    wrong = induced_flow(xy.double(), d.double(), T[0], T[2], K, depth_j=clip.depths[1].double())[1]
    assert wrong.sum() < 0.5 * valid.sum()
    # identity motion: every pixel stays where it is
    same, ok = induced_flow(xy.double(), d.double(), T[0], T[0], clip.intrinsics.double())
    assert torch.allclose(same[ok], xy.double()[ok], atol=1e-6)


def test_augmentation_keeps_geometry_consistent(world):
    aug = Augmentation(crop=(80, 200))
    clip = ClipDataset([world], clip_length=3, augmentation=aug, seed=0)[0]
    raw = ClipDataset([world], clip_length=3, seed=0)[0]
    assert clip.images.shape == (3, 3, 80, 200)
    # rescaled scene: depth ratio equals translation ratio (one factor for the whole clip)
    s_depth = float(clip.depths[clip.depths > 0].median() / raw.depths[raw.depths > 0].median())
    t_aug = (clip.poses_wc[2, :3, 3] - clip.poses_wc[0, :3, 3]).norm()
    t_raw = (raw.poses_wc[2, :3, 3] - raw.poses_wc[0, :3, 3]).norm()
    assert abs(float(t_aug / t_raw) - s_depth) < 0.05 * s_depth
    assert not torch.equal(clip.images, raw.images[:, :, :80, :200])  # photometric jitter applied


def test_sequences_without_depth_or_poses_are_refused(world, tmp_path):
    copy = tmp_path / "w"
    shutil.copytree(world.parents[1], copy)
    seq = copy / "sequences" / world.name
    shutil.rmtree(seq / "depth")
    with pytest.raises(DatasetError, match="depth"):
        ClipDataset([seq], clip_length=5)
    (copy / "poses" / f"{world.name}.txt").unlink()
    with pytest.raises(DatasetError, match="pose"):
        ClipDataset([seq], clip_length=5)
    with pytest.raises(DatasetError, match="no training data"):
        ClipDataset([], clip_length=5)


class _Toy(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.frozen = nn.Linear(3, 3)
        self.head = nn.Linear(3, 1)
        self.late = nn.Linear(1, 1)

    def forward(self, x):
        return self.late(self.head(x + 0.1 * torch.tanh(self.frozen(x))))


class _Data:
    def __init__(self) -> None:
        g = torch.Generator().manual_seed(0)
        self.x = torch.randn(32, 8, 3, generator=g)
        self.y = self.x.sum(-1, keepdim=True)

    def __len__(self) -> int:
        return 32

    def __getitem__(self, k):
        class C:  # the loop only needs `.source` beside what the loss reads
            source = f"toy:{k}"
        c = C()
        c.x, c.y = self.x[k] + 0.01 * torch.randn(8, 3), self.y[k]  # global RNG: resume must restore it
        return c


def _loss(net, clip, step):
    loss = ((net(clip.x) - clip.y) ** 2).mean()
    return loss, {"mse": float(loss.detach())}


def test_train_loop_decreases_loss_freezes_and_resumes_bit_for_bit(tmp_path):
    cfg = TrainConfig(steps=40, lr=5e-2, checkpoint_every=10, grad_clip=10.0)
    torch.manual_seed(0)
    net = _Toy()
    net.frozen.requires_grad_(False)  # like the backbone
    frozen0 = net.frozen.weight.clone()
    late0 = net.late.weight.clone()
    state = make_state(net, cfg)
    state = train_loop(state, cfg, _Data(), _loss, tmp_path / "a", frozen_prefixes={"late.": 20}, max_steps=20)
    assert torch.equal(net.frozen.weight, frozen0)
    assert torch.equal(net.late.weight, late0)  # frozen for the first 20 steps, like the prior-weight head
    ckpt = tmp_path / "a" / "last.pt"
    assert ckpt.is_file()
    state = train_loop(state, cfg, _Data(), _loss, tmp_path / "a", frozen_prefixes={"late.": 20})
    assert not torch.equal(net.late.weight, late0)  # released after step 20
    losses = [h["loss"] for h in state.history]
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])
    # resume from step 20 in a fresh process state: the next 20 steps repeat exactly
    torch.manual_seed(123)
    net2 = _Toy()
    net2.frozen.requires_grad_(False)
    state2 = make_state(net2, cfg)
    load_training_checkpoint(_step20(tmp_path, cfg), state2)
    assert state2.step == 20
    state2 = train_loop(state2, cfg, _Data(), _loss, tmp_path / "b", frozen_prefixes={"late.": 20})
    assert [h["loss"] for h in state2.history[20:]] == losses[20:]
    for a, b in zip(net.parameters(), net2.parameters()):
        assert torch.equal(a, b)


def _step20(tmp_path: Path, cfg: TrainConfig) -> Path:
    """The same run stopped at step 20, checkpointed (what an interrupted run leaves)."""
    torch.manual_seed(0)
    net = _Toy()
    net.frozen.requires_grad_(False)
    state = make_state(net, cfg)
    train_loop(state, cfg, _Data(), _loss, tmp_path / "c", frozen_prefixes={"late.": 20}, max_steps=20)
    return tmp_path / "c" / "last.pt"


def test_bad_training_checkpoints_fail_clearly(tmp_path):
    cfg = TrainConfig(steps=5)
    state = make_state(_Toy(), cfg)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(WeightsError, match="not a readable"):
        load_training_checkpoint(bad, state)
    torch.save({"model": {}}, tmp_path / "foreign.pt")
    with pytest.raises(WeightsError, match="not a dinovo-slam training checkpoint"):
        load_training_checkpoint(tmp_path / "foreign.pt", state)


def test_ranks_take_disjoint_clips():
    seen = [{clip_order(64, 0, s, Distributed(r, 2, r)) for s in range(32)} for r in range(2)]
    assert not seen[0] & seen[1] and len(seen[0] | seen[1]) == 64
