"""Weights: our checkpoint format, the official Depth Anything v2 and DPVO layouts (state dicts built here in
those key layouts, checked against key lists written down from the official sources), and the errors."""
from __future__ import annotations

import logging

import pytest
import torch

from dinovo_slam.errors import WeightsError
from dinovo_slam.frontend.nets import NetConfig
from dinovo_slam.frontend.weights import (
    build_net,
    da2_to_ours,
    load_net,
    ours_to_da2,
    save_checkpoint,
)




# ---- the official key lists, written down from Depth-Anything-V2 (depth_anything_v2/dinov2.py, dpt.py,
# util/blocks.py: DINOv2 vits, block_chunks=0, init_values=1, use_clstoken=False, features 64,
# out_channels [48, 96, 192, 384]) and DPVO (dpvo/extractor.py BasicEncoder4, dpvo/net.py Update,
# dpvo/blocks.py SoftAgg / GatedResidual) -------------------------------------------------------------

def official_da2_vits_keys() -> set[str]:
    keys = {"pretrained.cls_token", "pretrained.pos_embed", "pretrained.mask_token",
            "pretrained.patch_embed.proj.weight", "pretrained.patch_embed.proj.bias",
            "pretrained.norm.weight", "pretrained.norm.bias"}
    for b in range(12):
        for m in ("norm1", "attn.qkv", "attn.proj", "norm2", "mlp.fc1", "mlp.fc2"):
            keys |= {f"pretrained.blocks.{b}.{m}.weight", f"pretrained.blocks.{b}.{m}.bias"}
        keys |= {f"pretrained.blocks.{b}.ls1.gamma", f"pretrained.blocks.{b}.ls2.gamma"}
    h = "depth_head."
    for i in range(4):
        keys |= {f"{h}projects.{i}.weight", f"{h}projects.{i}.bias", f"{h}scratch.layer{i + 1}_rn.weight"}
    for i in (0, 1, 3):   # resize_layers.2 is an Identity
        keys |= {f"{h}resize_layers.{i}.weight", f"{h}resize_layers.{i}.bias"}
    for r in range(1, 5):
        for m in ("out_conv", "resConfUnit1.conv1", "resConfUnit1.conv2", "resConfUnit2.conv1",
                  "resConfUnit2.conv2"):
            keys |= {f"{h}scratch.refinenet{r}.{m}.weight", f"{h}scratch.refinenet{r}.{m}.bias"}
    for m in ("output_conv1", "output_conv2.0", "output_conv2.2"):
        keys |= {f"{h}scratch.{m}.weight", f"{h}scratch.{m}.bias"}
    return keys


DA2_SHAPES = {
    "pretrained.pos_embed": (1, 1370, 384),
    "pretrained.patch_embed.proj.weight": (384, 3, 14, 14),
    "pretrained.blocks.11.attn.qkv.weight": (1152, 384),
    "pretrained.blocks.0.mlp.fc1.weight": (1536, 384),
    "pretrained.mask_token": (1, 384),
    "depth_head.projects.0.weight": (48, 384, 1, 1),
    "depth_head.resize_layers.0.weight": (48, 48, 4, 4),
    "depth_head.resize_layers.1.weight": (96, 96, 2, 2),
    "depth_head.resize_layers.3.weight": (384, 384, 3, 3),
    "depth_head.scratch.layer4_rn.weight": (64, 384, 3, 3),
    "depth_head.scratch.output_conv1.weight": (32, 64, 3, 3),
    "depth_head.scratch.output_conv2.0.weight": (32, 32, 3, 3),
    "depth_head.scratch.output_conv2.2.weight": (1, 32, 1, 1),
}


def official_dpvo_keys() -> set[str]:
    keys = set()
    for enc in ("fnet", "inet"):
        convs = ["conv1", "conv2"]
        for layer in (1, 2):
            for blk in (0, 1):
                convs += [f"layer{layer}.{blk}.conv1", f"layer{layer}.{blk}.conv2"]
        convs.append("layer2.0.downsample.0")
        keys |= {f"patchify.{enc}.{c}.{p}" for c in convs for p in ("weight", "bias")}
    upd = ["c1.0", "c1.2", "c2.0", "c2.2", "norm", "gru.0", "gru.2", "corr.0", "corr.2", "corr.3", "corr.5",
           "d.1", "w.1"]
    upd += [f"agg_{a}.{x}" for a in ("kk", "ij") for x in "fgh"]
    upd += [f"gru.{g}.{x}" for g in (1, 3) for x in ("gate.0", "res.0", "res.2")]
    keys |= {f"update.{u}.{p}" for u in upd for p in ("weight", "bias")}
    return {"module." + k for k in keys} | {"module.update.lmbda"}


# ---- fixtures ---------------------------------------------------------------------------------------------

def _randomised(state: dict[str, torch.Tensor], seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(v.shape, generator=g) for k, v in state.items()}


@pytest.fixture(scope="module")
def da2_file(tmp_path_factory):
    """A file in the official Depth Anything v2 ViT-S layout, filled with values our init would never give."""
    torch.manual_seed(0)
    state = _randomised(ours_to_da2(build_net("dinovo").state_dict()), seed=1)
    path = tmp_path_factory.mktemp("da2") / "depth_anything_v2_vits.pth"
    torch.save(state, path)
    return path, state


def _dpvo_state(seed: int = 2) -> dict[str, torch.Tensor]:
    state = {"module." + k: v for k, v in _randomised(build_net("dpvo").state_dict(), seed).items()}
    state["module.update.lmbda"] = torch.tensor([1e-4])
    return state


def _tiny_images(b=1, h=28, w=56):
    return torch.rand(b, 3, h, w, generator=torch.Generator().manual_seed(5)) * 255


# ---- Depth Anything v2 ----------------------------------------------------------------------------------

def test_da2_layout_is_the_official_one(da2_file):
    _, state = da2_file
    assert set(state) == official_da2_vits_keys()
    for k, shape in DA2_SHAPES.items():
        assert tuple(state[k].shape) == shape, k


def test_da2_alone_is_refused_as_untrained(da2_file):
    path, _ = da2_file
    with pytest.raises(WeightsError, match="backbone and depth head only.*dinovo train"):
        load_net(path, "dinovo")


def test_da2_every_key_lands(da2_file, caplog):
    path, state = da2_file
    with caplog.at_level(logging.INFO, logger="dinovo_slam.frontend.weights"):
        net = load_net(path, "dinovo", allow_untrained=True)
    assert net.trained_for_tracking is False
    ours = net.state_dict()
    for k, v in da2_to_ours(state).items():
        assert torch.equal(ours[k], v), k
    ex = net.extractor
    # the other heads start from the depth head's fusion weights; the prior head has its widths throughout
    for name in ("prior_head", "match_head", "context_head"):
        head = getattr(ex, name)
        assert torch.equal(head.refinenet2.resConfUnit1.conv1.weight, ex.depth_head.refinenet2.resConfUnit1.conv1.weight)
    assert torch.equal(ex.prior_head.output_conv2[2].weight, ex.depth_head.output_conv2[2].weight)
    assert ex.match_head.output_conv2[2].weight.shape == (128, 64, 1, 1)   # width differs: left as initialised
    assert "initialised from the depth head" in caplog.text and "untrained for tracking" in caplog.text


def test_da2_missing_and_extra_keys_are_named(tmp_path, da2_file):
    _, state = da2_file
    broken = dict(state)
    del broken["pretrained.blocks.7.ls2.gamma"]
    broken["depth_head.scratch.refinenet5.out_conv.weight"] = torch.zeros(1)
    path = tmp_path / "broken.pth"
    torch.save(broken, path)
    with pytest.raises(WeightsError) as e:
        load_net(path, "dinovo", allow_untrained=True)
    msg = str(e.value)
    assert "missing keys (1): extractor.pretrained.blocks.7.ls2.gamma" in msg
    assert "unexpected keys (1)" in msg and "refinenet5.out_conv.weight" in msg


def test_da2_without_its_unused_tensors_loads(tmp_path, da2_file):
    _, state = da2_file
    lean = {k: v for k, v in state.items()
            if k != "pretrained.mask_token" and ".refinenet4.resConfUnit1." not in k}
    assert len(lean) == len(state) - 5
    torch.save(lean, tmp_path / "lean.pth")
    net = load_net(tmp_path / "lean.pth", "dinovo", allow_untrained=True)
    assert torch.equal(net.extractor.depth_head.refinenet3.out_conv.weight,
                       state["depth_head.scratch.refinenet3.out_conv.weight"])


def test_da2_shape_mismatch_and_other_sizes(tmp_path, da2_file):
    _, state = da2_file
    wrong = dict(state)
    wrong["depth_head.projects.1.weight"] = torch.zeros(97, 384, 1, 1)
    torch.save(wrong, tmp_path / "wrong.pth")
    with pytest.raises(WeightsError, match=r"shape mismatches \(1\): extractor.reassemble.projects.1.weight "
                                           r"\(file \(97, 384, 1, 1\), network \(96, 384, 1, 1\)\)"):
        load_net(tmp_path / "wrong.pth", "dinovo", allow_untrained=True)
    torch.save({"pretrained.cls_token": torch.zeros(1, 1, 1024), "depth_head.projects.0.weight": torch.zeros(1)},
               tmp_path / "vitl.pth")
    with pytest.raises(WeightsError, match="ViT-L"):
        load_net(tmp_path / "vitl.pth", "dinovo", allow_untrained=True)


def test_da2_for_dpvo_kind_is_refused(da2_file):
    with pytest.raises(WeightsError, match="kind=dinovo"):
        load_net(da2_file[0], "dpvo")


# ---- DPVO ------------------------------------------------------------------------------------------------

def test_dpvo_layout_every_key_lands(tmp_path):
    state = _dpvo_state()
    assert set(state) == official_dpvo_keys()
    path = tmp_path / "dpvo.pth"
    torch.save(state, path)
    net = load_net(path, "dpvo")
    assert net.kind == "dpvo" and net.trained_for_tracking
    ours = net.state_dict()
    assert "update.lmbda" not in ours
    for k, v in state.items():
        if k != "module.update.lmbda":
            assert torch.equal(ours[k[len("module."):]], v), k


def test_dpvo_missing_and_extra_keys_are_named(tmp_path):
    state = _dpvo_state()
    del state["module.update.agg_ij.h.bias"]
    state["module.patchify.fnet.layer3.0.conv1.weight"] = torch.zeros(3)
    torch.save(state, tmp_path / "dpvo.pth")
    with pytest.raises(WeightsError) as e:
        load_net(tmp_path / "dpvo.pth", "dpvo")
    msg = str(e.value)
    assert "missing keys (1): update.agg_ij.h.bias" in msg
    assert "unexpected keys (1): patchify.fnet.layer3.0.conv1.weight" in msg


def test_dpvo_for_dinovo_kind_is_refused(tmp_path):
    torch.save(_dpvo_state(), tmp_path / "dpvo.pth")
    with pytest.raises(WeightsError, match="frontend.kind=dpvo"):
        load_net(tmp_path / "dpvo.pth", "dinovo")


# ---- our format ------------------------------------------------------------------------------------------

def test_our_checkpoint_round_trips(tmp_path):
    torch.manual_seed(3)
    net = build_net("dinovo", NetConfig.preset("dinovo", "tiny")).eval()
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, net, extra={"step": 123, "frontend": {"patches_per_frame": 64}}, trained_for_tracking=True)
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["format"] == "dinovo-slam" and ckpt["format_version"] == 1 and ckpt["kind"] == "dinovo"
    assert ckpt["net_config"]["backbone"] == "tiny"
    loaded = load_net(path, "dinovo")
    assert loaded.net_config == net.net_config and loaded.checkpoint_extra["step"] == 123
    x = _tiny_images()
    with torch.no_grad():
        a, b = net.extract(x), loaded.extract(x)
        for name in ("fmap", "cmap", "idepth", "prior"):
            assert torch.equal(getattr(a, name), getattr(b, name)), name
        e = 6
        args = (torch.randn(e, 384), torch.randn(e, 384), torch.randn(e, 882),
                torch.tensor([0, 0, 0, 1, 1, 1]), torch.tensor([1, 2, 3, 0, 2, 3]), torch.tensor([0, 0, 0, 1, 1, 1]))
        for u, v in zip(net.update(*args), loaded.update(*args)):
            assert torch.equal(u, v)


def test_untrained_checkpoint_needs_consent(tmp_path):
    net = build_net("dpvo")
    save_checkpoint(tmp_path / "fresh.pt", net)          # a fresh net is marked untrained
    with pytest.raises(WeightsError, match="untrained"):
        load_net(tmp_path / "fresh.pt", "dpvo")
    assert load_net(tmp_path / "fresh.pt", "dpvo", allow_untrained=True).kind == "dpvo"


def test_our_checkpoint_kind_version_and_fit_errors(tmp_path):
    net = build_net("dinovo", NetConfig.preset("dinovo", "tiny"))
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, net, trained_for_tracking=True)
    with pytest.raises(WeightsError, match="kind=dinovo, but frontend.kind=dpvo"):
        load_net(path, "dpvo")
    ckpt = torch.load(path, weights_only=True)
    ckpt["format_version"] = 99
    torch.save(ckpt, tmp_path / "new.pt")
    with pytest.raises(WeightsError, match="format_version 99"):
        load_net(tmp_path / "new.pt", "dinovo")
    ckpt["format_version"] = 1
    del ckpt["model"]["update.norm.weight"]
    ckpt["model"]["update.extra.weight"] = torch.zeros(2)
    torch.save(ckpt, tmp_path / "unfit.pt")
    with pytest.raises(WeightsError, match=r"missing keys \(1\): update.norm.weight; "
                                           r"unexpected keys \(1\): update.extra.weight"):
        load_net(tmp_path / "unfit.pt", "dinovo")


# ---- broken and foreign files ----------------------------------------------------------------------------

def test_missing_file(tmp_path):
    with pytest.raises(WeightsError, match="not found"):
        load_net(tmp_path / "nope.pth", "dinovo")


def test_truncated_file(tmp_path):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, build_net("dpvo"), trained_for_tracking=True)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(WeightsError, match="truncated or not a checkpoint"):
        load_net(path, "dpvo")
    (tmp_path / "text.pth").write_text("hello, not a checkpoint\n")
    with pytest.raises(WeightsError, match="truncated or not a checkpoint"):
        load_net(tmp_path / "text.pth", "dpvo")


def test_foreign_file_names_its_keys(tmp_path):
    torch.save({"encoder.conv.weight": torch.zeros(1), "decoder.fc.bias": torch.zeros(1)}, tmp_path / "f.pth")
    with pytest.raises(WeightsError, match="not a known weights layout.*encoder.conv.weight, decoder.fc.bias"):
        load_net(tmp_path / "f.pth", "dinovo")
    torch.save(build_net("dinovo", NetConfig.preset("dinovo", "tiny")).state_dict(), tmp_path / "bare.pth")
    with pytest.raises(WeightsError, match="bare state dict .* without the net_config"):
        load_net(tmp_path / "bare.pth", "dinovo")
    torch.save([torch.zeros(1)], tmp_path / "list.pth")
    with pytest.raises(WeightsError, match="not a known weights layout"):
        load_net(tmp_path / "list.pth", "dinovo")


class _Arbitrary:
    pass


def test_pickled_objects_are_refused(tmp_path):
    torch.save({"obj": _Arbitrary()}, tmp_path / "obj.pth")
    with pytest.raises(WeightsError, match="Python objects .*_Arbitrary.* weights_only=True refuses"):
        load_net(tmp_path / "obj.pth", "dinovo")
