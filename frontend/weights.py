"""Building, saving and loading the learned frontend's networks.

Files `load_net` understands:
- our checkpoint: {"format": "dinovo-slam", "format_version": 1, "kind", "net_config", "model", "extra",
  "trained_for_tracking"}; the network is rebuilt from its own `net_config`;
- Depth Anything v2 ViT-S (`depth_anything_v2_vits.pth`, keys `pretrained.*`, `depth_head.*`) for kind=dinovo:
  backbone, reassemble layers and depth head come from it, the other three heads start from the depth head's
  fusion weights; the update operator stays random, so the result is *untrained for tracking* and loading it
  needs `allow_untrained=True` (training starts from it);
- DPVO (`dpvo.pth`, keys `module.patchify.fnet.*`, `module.patchify.inet.*`, `module.update.*`) for kind=dpvo.
Every failure is a WeightsError with one message saying what is wrong and with which keys.
"""
from __future__ import annotations

import logging
import os
import pickle
import re
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from dinovo_slam.errors import ConfigError, WeightsError

from .nets.model import KINDS, DinoVONet, DPVONet, NetConfig

log = logging.getLogger(__name__)

FORMAT = "dinovo-slam"
FORMAT_VERSION = 1
# how torch.load(weights_only=True) words a refusal of pickled objects (as opposed to a damaged file)
WEIGHTS_ONLY_REFUSAL = "Weights only load failed"
MAX_LISTED = 10          # keys named per category in an error message
# Depth Anything v2 checkpoints by the ViT's embedding width; only ViT-S has this architecture.
DA2_EMBED_DIMS = {384: "ViT-S", 768: "ViT-B", 1024: "ViT-L", 1536: "ViT-G"}
# official Depth Anything v2 prefix -> ours (inside DinoVONet); the first match wins
DA2_TO_OURS: tuple[tuple[str, str], ...] = (
    ("pretrained.", "extractor.pretrained."),
    ("depth_head.projects.", "extractor.reassemble.projects."),
    ("depth_head.resize_layers.", "extractor.reassemble.resize_layers."),
    ("depth_head.scratch.layer", "extractor.reassemble.layer"),       # layer1_rn .. layer4_rn
    ("depth_head.scratch.", "extractor.depth_head."),                  # refinenet*, output_conv*
)
DA2_OPTIONAL = ("extractor.pretrained.mask_token", "extractor.depth_head.refinenet4.resConfUnit1.")
DPVO_PREFIX = "module."
DPVO_DROPPED = ("update.lmbda",)   # a scalar the released dpvo.pth carries; no forward pass of the update uses it
DPVO_PARTS = ("patchify.fnet.", "patchify.inet.", "update.")
HEADS_FROM_DEPTH = ("prior_head", "match_head", "context_head")


def resolve_net_config(kind: str, net_config: NetConfig | Mapping[str, Any] | None) -> NetConfig:
    if kind not in KINDS:
        raise ConfigError(f"network kind {kind!r}: expected one of {list(KINDS)}")
    if net_config is None:
        cfg = NetConfig.preset(kind)
    elif isinstance(net_config, NetConfig):
        cfg = net_config
    else:
        cfg = NetConfig.from_dict({"kind": kind, **dict(net_config)})
    if cfg.kind != kind:
        raise ConfigError(f"net_config.kind={cfg.kind} does not match the requested kind={kind}")
    return cfg


def build_net(kind: str, net_config: NetConfig | Mapping[str, Any] | None = None) -> nn.Module:
    """A randomly initialised network of `kind` (dinovo | dpvo); marked untrained for tracking."""
    cfg = resolve_net_config(kind, net_config)
    net: nn.Module = DinoVONet(cfg) if kind == "dinovo" else DPVONet(cfg)
    net.trained_for_tracking = False
    net.checkpoint_extra = {}
    return net


def save_checkpoint(path: str | Path, net: nn.Module, extra: dict | None = None,
                    trained_for_tracking: bool | None = None) -> None:
    """Write our checkpoint format atomically (a crash leaves the old file, never a truncated one).

    `trained_for_tracking` defaults to the net's own mark (False for fresh and Depth-Anything-only nets, so a
    training loop sets `net.trained_for_tracking = True` or passes True once the update operator has trained).
    `extra` must hold plain values (numbers, strings, lists, dicts) so the file loads with weights_only.
    """
    if trained_for_tracking is None:
        trained_for_tracking = bool(getattr(net, "trained_for_tracking", True))
    ckpt = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": net.kind,
        "net_config": net.net_config.to_dict(),
        "trained_for_tracking": trained_for_tracking,
        "model": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "extra": dict(extra or {}),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(ckpt, f)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; a checkpoint is meant to be shared like any file
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_net(path: str | Path, kind: str, device: str | torch.device = "cpu",
             allow_untrained: bool = False) -> nn.Module:
    """The network of `kind` with the weights in `path` (any supported layout), in eval mode on `device`."""
    if kind not in KINDS:
        raise ConfigError(f"network kind {kind!r}: expected one of {list(KINDS)}")
    path = Path(path)
    obj = _read(path)
    layout = detect_layout(obj)
    if layout == "dinovo-slam":
        net = _from_ours(obj, path, kind)
    elif layout == "depth-anything-v2":
        if kind == "dinovo" and not allow_untrained:  # known before building anything
            _check_da2_width(obj, path)
            raise WeightsError(_untrained_message(path, layout))
        net = _from_da2(obj, path, kind)
    elif layout == "dpvo":
        net = _from_dpvo(obj, path, kind)
    elif layout == "bare-state-dict":
        raise WeightsError(f"{path}: a bare state dict of this program's network, without the net_config that "
                           "says how to build it; give the checkpoint written by save_checkpoint (dinovo train "
                           "writes weights.pt)")
    else:
        keys = list(obj)[:5] if isinstance(obj, Mapping) else []
        shown = f"; its first keys: {', '.join(map(str, keys))}" if keys else f" (a {type(obj).__name__})"
        raise WeightsError(f"{path}: not a known weights layout{shown}. Expected a dinovo-slam checkpoint, "
                           "Depth Anything v2 ViT-S (pretrained.*, depth_head.*) or DPVO's dpvo.pth "
                           "(module.patchify.*, module.update.*)")
    if not net.trained_for_tracking and not allow_untrained:
        raise WeightsError(_untrained_message(path, layout))
    return net.to(_device(device)).eval()


def _untrained_message(path: Path, layout: str) -> str:
    if layout == "depth-anything-v2":
        return (f"{path}: Depth Anything v2 weights give the backbone and depth head only; the matching, "
                "context and prior-weight heads and the update operator are untrained, so the frontend cannot "
                "track with them. Train first (dinovo train, starting from this file) and load the resulting "
                "checkpoint, or use frontend.kind=classical")
    return (f"{path}: this checkpoint is marked untrained for tracking (saved before training). Load a trained "
            "checkpoint (dinovo train writes them), or use frontend.kind=classical")


def _device(device: str | torch.device) -> torch.device:
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _read(path: Path) -> Any:
    if not path.exists():
        raise WeightsError(f"weights file not found: {path}")
    if not path.is_file():
        raise WeightsError(f"weights path is not a file: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if WEIGHTS_ONLY_REFUSAL not in str(e):
            raise WeightsError(f"{path}: cannot read it as a torch file; it is truncated or not a checkpoint "
                               f"(UnpicklingError: {str(e).splitlines()[0] if str(e) else ''})") from e
        # weights_only refuses arbitrary objects: we never execute code pickled into a weights file
        culprit = re.search(r"GLOBAL (\S+)", str(e))
        named = f" (such as {culprit.group(1)})" if culprit else ""
        raise WeightsError(f"{path}: not a plain tensor checkpoint: it holds Python objects{named} that loading "
                           "with weights_only=True refuses; save the state dict alone (tensors, numbers, "
                           "strings)") from e
    except Exception as e:  # noqa: BLE001 - torch raises many types for damaged files (KeyError, EOFError, ...)
        raise WeightsError(f"{path}: cannot read it as a torch file; it is truncated or not a checkpoint "
                           f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from e


def _unwrap(obj: Any) -> Any:
    """Some tools nest the state dict one level down; look inside before giving up."""
    if isinstance(obj, Mapping) and obj.get("format") != FORMAT:
        for key in ("state_dict", "model"):
            inner = obj.get(key)
            if isinstance(inner, Mapping) and inner and all(isinstance(v, Tensor) for v in inner.values()):
                return inner
    return obj


def detect_layout(obj: Any) -> str:
    """dinovo-slam | depth-anything-v2 | dpvo | bare-state-dict (our network's, no config) | unknown."""
    if isinstance(obj, Mapping) and obj.get("format") == FORMAT:
        return "dinovo-slam"
    obj = _unwrap(obj)
    if not isinstance(obj, Mapping) or not obj:
        return "unknown"
    keys = [str(k) for k in obj]
    if any(k.startswith("pretrained.") for k in keys) and any(k.startswith("depth_head.") for k in keys):
        return "depth-anything-v2"
    stripped = [k[len(DPVO_PREFIX):] if k.startswith(DPVO_PREFIX) else k for k in keys]
    if any(k.startswith(DPVO_PARTS[0]) or k.startswith(DPVO_PARTS[1]) for k in stripped):
        return "dpvo"
    if any(k.startswith("extractor.pretrained.") for k in keys):
        return "bare-state-dict"
    return "unknown"


def _from_ours(ckpt: Mapping[str, Any], path: Path, kind: str) -> nn.Module:
    version = ckpt.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise WeightsError(f"{path}: checkpoint format_version {version!r} is newer than this program reads "
                           f"(up to {FORMAT_VERSION}); update dinovo-slam")
    file_kind = ckpt.get("kind")
    if file_kind != kind:
        raise WeightsError(f"{path}: a checkpoint of kind={file_kind}, but frontend.kind={kind}; "
                           f"use --set frontend.kind={file_kind} or a {kind} checkpoint")
    for key in ("net_config", "model"):
        if not isinstance(ckpt.get(key), Mapping):
            raise WeightsError(f"{path}: dinovo-slam checkpoint without a valid '{key}' entry")
    try:
        cfg = NetConfig.from_dict({"kind": kind, **dict(ckpt["net_config"])})
    except ConfigError as e:
        raise WeightsError(f"{path}: its net_config does not describe a network this version builds: {e}") from e
    net = build_net(kind, cfg)
    load_exact(net, ckpt["model"], f"{path} ({kind}, {cfg.backbone})")
    net.trained_for_tracking = bool(ckpt.get("trained_for_tracking", True))
    net.checkpoint_extra = dict(ckpt.get("extra") or {})
    return net


def _from_da2(obj: Any, path: Path, kind: str) -> nn.Module:
    if kind != "dinovo":
        raise WeightsError(f"{path}: Depth Anything v2 weights are for frontend.kind=dinovo, not {kind}")
    state = _unwrap(obj)
    _check_da2_width(state, path)
    net = build_net("dinovo")
    ours = da2_to_ours(state)
    # derived files often drop the two tensors no forward pass uses; they may be absent
    covered = [k for k in net.state_dict() if any(k.startswith(dst) for _, dst in DA2_TO_OURS)
               and (k in ours or not k.startswith(DA2_OPTIONAL))]
    load_exact(net, ours, f"{path} (Depth Anything v2 ViT-S)", expected=covered)
    report = init_heads_from_depth(net.extractor)
    log.info("%s: loaded Depth Anything v2 backbone, reassemble layers and depth head (%d tensors); %s; "
             "update operator random: untrained for tracking", path, len(ours), report)
    return net


def _from_dpvo(obj: Any, path: Path, kind: str) -> nn.Module:
    if kind != "dpvo":
        raise WeightsError(f"{path}: DPVO weights (patchify.fnet/inet, update) are for frontend.kind=dpvo, "
                           f"not {kind}; the dinovo frontend needs a dinovo-slam checkpoint")
    net = build_net("dpvo")
    load_exact(net, dpvo_to_ours(_unwrap(obj)), f"{path} (DPVO)")
    net.trained_for_tracking = True
    return net


def _check_da2_width(obj: Any, path: Path) -> None:
    cls = _unwrap(obj).get("pretrained.cls_token")
    width = int(cls.shape[-1]) if isinstance(cls, Tensor) else None
    if width != NetConfig.preset("dinovo").embed_dim:
        name = DA2_EMBED_DIMS.get(width or -1, f"embedding width {width}")
        raise WeightsError(f"{path}: Depth Anything v2 {name} weights; this frontend uses the ViT-S model "
                           "(depth_anything_v2_vits.pth)")


def da2_to_ours(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Official Depth Anything v2 keys -> DinoVONet keys; keys without a mapping keep their name (and are then
    reported as unexpected)."""
    out = {}
    for k, v in state.items():
        for src, dst in DA2_TO_OURS:
            if k.startswith(src):
                k = dst + k[len(src):]
                break
        out[k] = v
    return out


def ours_to_da2(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The inverse of `da2_to_ours` for the tensors Depth Anything v2 has (builds official-layout files)."""
    out = {}
    for k, v in state.items():
        for src, dst in DA2_TO_OURS:
            if k.startswith(dst):
                out[src + k[len(dst):]] = v
                break
    return out


def dpvo_to_ours(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    out = {}
    for k, v in state.items():
        k = k[len(DPVO_PREFIX):] if k.startswith(DPVO_PREFIX) else k
        if k not in DPVO_DROPPED:
            out[k] = v
    return out


def load_exact(net: nn.Module, state: Mapping[str, Any], what: str, expected: list[str] | None = None) -> None:
    """Load `state` into `net`; every key of `expected` (default: all of net's) must be present with its shape
    and nothing else may be there. Otherwise one WeightsError listing missing / unexpected / mismatched keys."""
    own = net.state_dict()
    expected = list(own) if expected is None else expected
    wanted = set(expected)
    missing = [k for k in expected if k not in state]
    unexpected = [str(k) for k in state if k not in wanted]
    mismatched = [f"{k} (file {tuple(state[k].shape)}, network {tuple(own[k].shape)})"
                  for k in expected if k in state and isinstance(state[k], Tensor)
                  and state[k].shape != own[k].shape]
    not_tensors = [k for k in expected if k in state and not isinstance(state[k], Tensor)]
    listed = (("missing key", missing), ("unexpected key", unexpected), ("shape mismatche", mismatched),
              ("non-tensor entrie", not_tensors))
    problems = [_listing(title, items) for title, items in listed if items]
    if problems:
        raise WeightsError(f"{what} does not fit the network: " + "; ".join(problems))
    with torch.no_grad():
        for k in expected:
            own[k].copy_(state[k])


def _listing(title: str, items: list[str]) -> str:
    more = f", ... ({len(items) - MAX_LISTED} more)" if len(items) > MAX_LISTED else ""
    return f"{title}s ({len(items)}): {', '.join(items[:MAX_LISTED])}{more}"


def init_heads_from_depth(extractor: nn.Module) -> str:
    """Copy the depth head's tensors into the prior, matching and context heads wherever name and shape agree
    (the fusion blocks always; the output stack where the widths are the depth head's). Returns a summary."""
    src = extractor.depth_head.state_dict()
    parts = []
    with torch.no_grad():
        for name in HEADS_FROM_DEPTH:
            dst = getattr(extractor, name).state_dict()
            same = [k for k, v in dst.items() if k in src and src[k].shape == v.shape]
            for k in same:
                dst[k].copy_(src[k])
            parts.append(f"{name} {len(same)}/{len(dst)}")
    return "heads initialised from the depth head's fusion weights where shapes match: " + ", ".join(parts)
