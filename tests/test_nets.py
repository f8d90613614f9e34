"""The frontend networks: shapes and strides of every head, input sizes off the ViT grid, the frozen backbone,
the ViT's pieces against hand-computed answers, and DPVO's encoders."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from dinovo_slam.errors import ConfigError
from dinovo_slam.frontend.nets import DinoVONet, DPVONet, FeatureMaps, NetConfig
from dinovo_slam.frontend.nets.dpvo_encoders import OUTPUT_SCALE
from dinovo_slam.frontend.nets.vit import Attention, DinoViT, grid_multiple

MATCH_DIM, CONTEXT_DIM = 128, 384





def _images(b: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g) * 255.0


def _check_maps(fm: FeatureMaps, b: int, h: int, w: int, with_depth: bool = True) -> None:
    assert fm.fmap.shape == (b, MATCH_DIM, h // 4, w // 4)
    assert fm.cmap.shape == (b, CONTEXT_DIM, h // 4, w // 4)
    assert torch.isfinite(fm.fmap).all() and torch.isfinite(fm.cmap).all()
    assert fm.fmap.is_contiguous() and fm.cmap.is_contiguous()
    if not with_depth:
        assert fm.idepth is None and fm.prior is None
        return
    assert fm.idepth.shape == (b, 1, h // 4, w // 4)
    assert fm.prior.shape == (b, 1, h // 4, w // 4)
    assert (fm.idepth >= 0).all()                           # ReLU output: a relative inverse depth
    assert ((fm.prior > 0) & (fm.prior < 1)).all()          # sigmoid output


@pytest.fixture(scope="module")
def tiny() -> DinoVONet:
    torch.manual_seed(0)
    return DinoVONet(NetConfig.preset("dinovo", "tiny")).eval()


@pytest.mark.parametrize("h, w", [(56, 112), (60, 100), (64, 48)])
def test_tiny_heads_shape_and_stride(tiny, h, w):
    with torch.no_grad():
        _check_maps(tiny.extract(_images(2, h, w)), 2, h, w)


def test_fast_depth_path_keeps_shapes():
    torch.manual_seed(4)
    net = DinoVONet(NetConfig.preset("dinovo", "tiny")).eval()
    x = _images(1, 60, 100)
    with torch.no_grad():
        net.extractor.depth_head.output_conv2[2].bias.fill_(1.0)  # keep the random ReLU output off zero
        official = net.extract(x).idepth
        net.extractor.full_res_depth = False
        fast = net.extract(x).idepth
    assert fast.shape == official.shape == (1, 1, 15, 25) and (fast > 0).all() and (official > 0).all()
    assert not torch.allclose(fast, official)


def test_size_off_the_vit_grid_uses_nearest_multiple(tiny):
    enc = tiny.extractor.encode(_images(1, 60, 100))
    assert enc.vit_size == (56, 98) and enc.grid == (4, 7) and enc.out_size == (15, 25)
    assert [t.shape for t in enc.tokens] == [torch.Size([1, 28, 96])] * 4
    assert grid_multiple(196, 14) == 196 and grid_multiple(616, 14) == 616
    assert grid_multiple(62, 14) == 56 and grid_multiple(64, 14) == 70 and grid_multiple(4, 14) == 14


def test_size_not_multiple_of_4_is_an_error(tiny):
    with pytest.raises(ValueError, match="multiple of 4"):
        tiny.extract(_images(1, 58, 100))


def test_batch_items_are_independent(tiny):
    x = _images(2, 56, 84)
    with torch.no_grad():
        both = tiny.extract(x)
        one = tiny.extract(x[1:])
    torch.testing.assert_close(both.fmap[1:], one.fmap, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(both.idepth[1:], one.idepth, rtol=1e-4, atol=1e-5)


def test_vits14_full_layout_forward_and_frozen_backbone():
    torch.manual_seed(0)
    net = DinoVONet()  # the paper's configuration: ViT-S/14 of Depth Anything v2
    ex = net.extractor
    assert net.kind == "dinovo" and net.net_config.backbone == "vits14"
    assert len(ex.pretrained.blocks) == 12 and ex.pretrained.embed_dim == 384
    assert ex.pretrained.blocks[0].attn.num_heads == 6
    assert not any(p.requires_grad for p in ex.pretrained.parameters())
    net.train()
    assert not ex.pretrained.training and ex.match_head.training
    fm = net.extract(_images(1, 56, 112))
    _check_maps(fm, 1, 56, 112)
    (fm.fmap.mean() + fm.cmap.mean() + fm.idepth.mean() + fm.prior.mean()).backward()
    assert all(p.grad is None for p in ex.pretrained.parameters())
    assert ex.match_head.output_conv2[2].weight.grad is not None
    assert ex.reassemble.layer1_rn.weight.grad is not None


def test_tiny_backbone_trainable_by_flag_and_every_trainable_parameter_gets_a_gradient():
    net = DinoVONet(NetConfig.preset("dinovo", "tiny", freeze_backbone=False))
    fm = net.extract(_images(1, 28, 28))
    (fm.fmap.sum() + fm.cmap.sum() + fm.idepth.sum() + fm.prior.sum()).backward()
    assert net.extractor.pretrained.blocks[0].attn.qkv.weight.grad is not None
    # no trainable parameter is left out of the graph (DistributedDataParallel requires it)
    idle = [n for n, p in net.extractor.named_parameters() if p.requires_grad and p.grad is None]
    assert idle == []
    assert not net.extractor.pretrained.mask_token.requires_grad
    frozen = DinoVONet(NetConfig.preset("dinovo", "tiny", freeze_backbone=True))
    assert not any(p.requires_grad for p in frozen.extractor.pretrained.parameters())


def test_attention_matches_explicit_softmax():
    torch.manual_seed(1)
    attn = Attention(12, 3)
    x = torch.randn(2, 5, 12)
    qkv = attn.qkv(x).reshape(2, 5, 3, 3, 4).permute(2, 0, 3, 1, 4)
    weights = ((qkv[0] * 4 ** -0.5) @ qkv[1].transpose(-2, -1)).softmax(-1)
    expected = attn.proj((weights @ qkv[2]).transpose(1, 2).reshape(2, 5, 12))
    torch.testing.assert_close(attn(x), expected, rtol=1e-5, atol=1e-6)


def test_position_embedding_interpolation():
    vit = DinoViT(embed_dim=8, depth=1, num_heads=2, patch_size=14, pos_grid=37)
    # at the pretraining grid the table is used as is
    assert torch.equal(vit._pos_embed(37, 37, torch.float32), vit.pos_embed)
    with torch.no_grad():
        vit.pos_embed[:, 0] = 5.0       # class token entry
        vit.pos_embed[:, 1:] = 2.0      # a constant table stays constant under bicubic resizing
    pos = vit._pos_embed(4, 7, torch.float32)
    assert pos.shape == (1, 1 + 28, 8)
    assert torch.allclose(pos[:, 0], torch.full((1, 8), 5.0))
    assert torch.allclose(pos[:, 1:], torch.full((1, 28, 8), 2.0), atol=1e-5)


def test_intermediate_layers_are_normed_blocks():
    torch.manual_seed(2)
    vit = DinoViT(embed_dim=12, depth=3, num_heads=2, patch_size=14, pos_grid=4).eval()
    x = torch.randn(1, 3, 28, 42)
    t = vit.tokens(x)
    after = []
    for blk in vit.blocks:
        t = blk(t)
        after.append(vit.norm(t))
    out = vit.intermediate_layers(x, [0, 2])
    torch.testing.assert_close(out[0][0], after[0][:, 1:])
    torch.testing.assert_close(out[1][1], after[2][:, 0])
    assert out[1][0].shape == (1, 6, 12)


def test_net_config_validation_and_round_trip():
    cfg = NetConfig.preset("dinovo", "tiny")
    assert NetConfig.from_dict(cfg.to_dict()) == cfg
    assert NetConfig.from_dict({"kind": "dinovo"}) == NetConfig.preset("dinovo")
    with pytest.raises(ConfigError, match="unknown keys"):
        NetConfig.from_dict({"kind": "dinovo", "embed_dimm": 3})
    with pytest.raises(ConfigError, match="backbone"):
        NetConfig(kind="dpvo", backbone="vits14")
    with pytest.raises(ConfigError, match="layers"):
        NetConfig.preset("dinovo", "tiny", layers=(0, 1, 2, 9))


def test_dpvo_encoders_shape_scale_and_channel_order():
    torch.manual_seed(3)
    net = DPVONet().eval()
    assert net.kind == "dpvo"
    x = _images(2, 60, 100)
    with torch.no_grad():
        fm = net.extract(x)
        _check_maps(fm, 2, 60, 100, with_depth=False)
        # DPVO's input scaling on BGR, outputs / 4
        bgr = 2.0 * (x[:, [2, 1, 0]] / 255.0) - 0.5
        torch.testing.assert_close(fm.fmap, net.patchify.fnet(bgr) * OUTPUT_SCALE)
        torch.testing.assert_close(fm.cmap, net.patchify.inet(bgr) * OUTPUT_SCALE)
