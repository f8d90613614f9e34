"""The learning ladder of the learned frontend (issue "The learned frontend must be shown to learn").

    .venv/bin/python benchmarks/learning_ladder.py overfit                  # rung 1: one clip
    .venv/bin/python benchmarks/learning_ladder.py generalise --weights W   # rung 2: unseen clips
    .venv/bin/python benchmarks/learning_ladder.py speed                    # training steps per hour

overfit: a freshly initialised network of the training preset (`-c train_cpu`: the reduced network) is
trained on ONE clip of a synthetic drive for --steps steps; the flow error of the update operator's predicted
correspondences on that clip (dinovo_slam/train/ladder.py) is measured before, every --every steps and after.
The rung asks for a 10x fall within a few hundred steps.

generalise: the flow error and the weight/error rank correlation of a trained network (--weights) against an
untrained one of the same architecture, on clips of drives whose seeds training never used (--seeds).

speed: seconds per training step of the preset's network, the full architecture (match 128, context 384)
against the preset's, one thread and all threads.

Results go to benchmarks/results/learning_ladder_<rung>.json and print as one JSON line last.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from dinovo_slam.config import load_config  # noqa: E402
from dinovo_slam.train.clips import ClipDataset  # noqa: E402
from dinovo_slam.train.ladder import flow_report, overfit  # noqa: E402
from dinovo_slam.train.objective import clip_loss  # noqa: E402
from dinovo_slam.train.run import (build_training_net, objective_config, synthetic_sequences,  # noqa: E402
                                  training_architecture)

RESULTS = ROOT / "benchmarks" / "results"
CACHE = ROOT / "runs" / "bench_ladder"


def _config(args: argparse.Namespace):
    return load_config(args.config, args.overrides)


def _clips(cfg, specs: list[str], per_sequence: int, seed: int) -> list:
    t = cfg.train
    roots = synthetic_sequences(specs, CACHE / "synthetic", t.synthetic_size)
    out = []
    for root in roots:
        ds = ClipDataset([root], clip_length=t.clip_length, augmentation=None, seed=seed)
        step = max(1, len(ds) // per_sequence)
        out += [ds[k] for k in range(0, len(ds), step)][:per_sequence]
    return out


def _machine() -> str:
    return f"{platform.node()} ({platform.processor() or platform.machine()}), torch threads {torch.get_num_threads()}"


def cmd_overfit(args: argparse.Namespace) -> dict:
    cfg = _config(args)
    torch.manual_seed(args.seed)
    clip = _clips(cfg, [args.clip_world], 1, args.seed)[0]
    net = build_training_net(cfg)
    obj = objective_config(cfg)
    res = overfit(net, clip, obj, args.steps, lr=args.lr, every=args.every, seed=args.seed,
                  on_measure=lambda r: print(json.dumps(r), flush=True))
    return {"rung": "overfit", "config": args.config, "overrides": args.overrides, "clip": clip.source,
            "lr": args.lr, "machine": _machine(), **res.as_dict()}


def cmd_generalise(args: argparse.Namespace) -> dict:
    from dinovo_slam.frontend.weights import build_net, load_net

    trained = load_net(args.weights, "dinovo")
    cfg = _config(args)
    obj = objective_config(cfg)
    clips = _clips(cfg, [f"{args.world}:{args.frames}:{s}" for s in args.seeds], args.clips_per_drive, 0)
    torch.manual_seed(args.seed)
    untrained = build_net("dinovo", trained.net_config)
    out = {"rung": "generalise", "weights": str(args.weights), "seeds": args.seeds, "clips": len(clips),
           "machine": _machine()}
    for name, net in (("untrained", untrained), ("trained", trained)):
        out[name] = flow_report(net, clips, obj, args.seed).as_dict()
        print(name, json.dumps(out[name]), flush=True)
    out["epe_ratio_untrained_over_trained"] = round(out["untrained"]["final_epe"] / out["trained"]["final_epe"], 3)
    return out


def cmd_speed(args: argparse.Namespace) -> dict:
    from dinovo_slam.frontend.weights import build_net

    cfg = _config(args)
    obj = objective_config(cfg)
    t = cfg.train
    clips = _clips(cfg, [args.clip_world], 4, args.seed)
    full, arch = training_architecture(t, channels=False), training_architecture(t)
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for label, a in (("full (match 128, context 384)", full), (f"{args.config}", arch)):
            net = build_net("dinovo", a)
            opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=1e-4)

            def step(k: int) -> None:
                loss, _ = clip_loss(net, clips[k % len(clips)], 10**9, obj, torch.Generator().manual_seed(k))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()

            step(0)
            t0 = time.perf_counter()
            for k in range(1, args.steps + 1):
                step(k)
            s = (time.perf_counter() - t0) / args.steps
            rows.append({"threads": threads, "network": label, "arch": a, "s_per_step": round(s, 3),
                         "steps_per_hour": round(3600 / s)})
            print(json.dumps(rows[-1]), flush=True)
    return {"rung": "speed", "config": args.config, "overrides": args.overrides, "machine": platform.node(),
            "clip_length": t.clip_length, "update_steps": t.update_steps, "patches_per_frame": t.patches_per_frame,
            "size": list(t.synthetic_size), "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="rung", required=True)
    for name in ("overfit", "generalise", "speed"):
        p = sub.add_parser(name)
        p.add_argument("-c", "--config", default="train_cpu")
        p.add_argument("--set", dest="overrides", action="append", default=[])
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--threads", type=int, nargs="+", default=[1])
        p.add_argument("--json", type=Path, default=None)
        p.add_argument("--clip-world", default="driving_loop:120:11", help="WORLD:FRAMES:SEED of the clip")
        if name == "overfit":
            p.add_argument("--steps", type=int, default=300)
            p.add_argument("--every", type=int, default=25)
            p.add_argument("--lr", type=float, default=1e-3)
        if name == "generalise":
            p.add_argument("--weights", type=Path, required=True)
            p.add_argument("--world", default="driving_loop")
            p.add_argument("--frames", type=int, default=150)
            p.add_argument("--seeds", type=int, nargs="+", default=[201, 202, 203])
            p.add_argument("--clips-per-drive", type=int, default=6)
        if name == "speed":
            p.add_argument("--steps", type=int, default=3)
    args = ap.parse_args()
    if args.rung != "speed":
        torch.set_num_threads(args.threads[0])
    out = {"overfit": cmd_overfit, "generalise": cmd_generalise, "speed": cmd_speed}[args.rung](args)
    path = args.json or RESULTS / f"learning_ladder_{args.rung}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps({k: v for k, v in out.items() if k not in ("history", "rows")}))


if __name__ == "__main__":
    main()
