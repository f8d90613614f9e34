"""Time the feature extractors of the learned frontends, stage by stage (randomly initialised weights: the
cost does not depend on the values).

    .venv/bin/python benchmarks/extractor_speed.py [--backbone vits14|tiny|dpvo] [--height 196 --width 616]
        [--frames 10] [--device cpu|cuda] [--dtype float32|bfloat16] [--threads N] [--fast-depth]

Prints one line per stage (median ms over the frames after a warm-up) and a final JSON line.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import torch

from dinovo_slam.frontend.nets import NetConfig
from dinovo_slam.frontend.weights import build_net


def _timed(fn: Callable[[], object], device: torch.device) -> tuple[float, object]:
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    out = fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t0) * 1000.0, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backbone", default="vits14", choices=["vits14", "tiny", "dpvo"])
    ap.add_argument("--height", type=int, default=196)
    ap.add_argument("--width", type=int, default=616)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--fast-depth", action="store_true",
                    help="depth head at 1/4 resolution instead of Depth Anything v2's full-resolution output")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    torch.manual_seed(0)
    kind = "dpvo" if args.backbone == "dpvo" else "dinovo"
    net = build_net(kind, NetConfig.preset(kind, None if kind == "dpvo" else args.backbone))
    net = net.to(device=device, dtype=dtype).eval()
    if args.fast_depth and kind == "dinovo":
        net.extractor.full_res_depth = False
    images = (torch.rand(1, 3, args.height, args.width, device=device) * 255).to(dtype)

    times: dict[str, list[float]] = {}
    with torch.inference_mode():
        for i in range(args.frames + 1):  # frame 0 warms up
            stage: dict[str, float] = {}
            if kind == "dpvo":
                stage["encoders"], _ = _timed(lambda: net.extract(images), device)
            else:
                ex = net.extractor
                stage["backbone"], enc = _timed(lambda: ex.encode(images), device)
                stage["reassemble"], layers = _timed(lambda: ex.reassembled(enc), device)
                for name in ("match_head", "context_head", "depth_head", "prior_head"):
                    head = getattr(ex, name)
                    stage[name], _ = _timed(lambda: head(layers, enc.out_size, enc.vit_size), device)
            stage["total"] = sum(stage.values())
            if i:
                for k, v in stage.items():
                    times.setdefault(k, []).append(v)
    med = {k: round(statistics.median(v), 2) for k, v in times.items()}
    for k, v in med.items():
        print(f"{k:>14s} {v:9.2f} ms")
    result = {"backbone": args.backbone, "height": args.height, "width": args.width, "device": str(device),
              "dtype": args.dtype, "fast_depth": args.fast_depth, "threads": torch.get_num_threads(), "ms": med,
              "fps": round(1000.0 / med["total"], 2)}
    if device.type == "cuda":
        result["peak_mem_mb"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
