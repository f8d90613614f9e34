"""The learning ladder of the learned frontend (issue "The learned frontend must be shown to learn").

    .venv/bin/python benchmarks/learning_ladder.py overfit                  # rung 1: one clip
    .venv/bin/python benchmarks/learning_ladder.py generalise --weights W   # rung 2: unseen clips
    .venv/bin/python benchmarks/learning_ladder.py speed                    # training steps per hour
    .venv/bin/python benchmarks/learning_ladder.py track --weights W        # rung 3 + the paper's ablation
    .venv/bin/python benchmarks/learning_ladder.py features --weights W     # do the matching features match?
    .venv/bin/python benchmarks/learning_ladder.py operator --weights W     # the update operator in a run

overfit: a freshly initialised network of the training preset (`-c train_cpu`: the reduced network) is
trained on ONE clip of a synthetic drive for --steps steps; the flow error of the update operator's predicted
correspondences on that clip (dinovo_slam/train/ladder.py) is measured before, every --every steps and after.
The rung asks for a 10x fall within a few hundred steps of the smallest configuration (--smallest).

generalise: the flow error and the weight/error rank correlation of a trained network (--weights) against an
untrained one of the same architecture, on clips of drives whose seeds training never used (--seeds).

track: `dinovo run` on unseen 150-frame drives (--seeds; none used in training) with the trained network as
Ours (adaptive selector), Ours(random) (random patches), Ours(w/o depth) (every patch starts at the constant
inverse depth, no depth prior) and the classical frontend, each in its own process, and the preset driven by
the ground-truth flow oracle (what its geometry reaches with every flow right): ATE (Sim(3)), % of path,
fps. The rung asks for ATE <= 2 % of the path.

features: the hit rate of the matching features (dinovo_slam/train/match_quality.py: is the true match the
best correlation of a 13x13 window, within a pixel?) on unseen clips, for the trained network, an untrained
one of its architecture and the raw image's 3x3 patches (a hand-made reference), against chance.

operator: the learned frontend run on an unseen drive (--seeds, first one) with the ground-truth flow oracle
beside the network: for every edge of every update, the network's flow correction against the one that would
put the edge on its true pixel (their cosine, the network's magnitude over the true one, the error by the
true correction's size and by frame gap, the weight/error rank correlation), the run's ATE, and how each
edge's last measurement errs along its true flow (a fraction short of it is a scale lost every frame).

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
from dinovo_slam.train.ladder import SMALLEST, flow_report, overfit, smallest_clip  # noqa: E402
from dinovo_slam.train.objective import clip_loss  # noqa: E402
from dinovo_slam.train.trainer import autocast  # noqa: E402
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
    if args.smallest:
        args.overrides = [*SMALLEST, *args.overrides]
    cfg = _config(args)
    torch.manual_seed(args.seed)
    if args.smallest:
        clip = smallest_clip(cfg, CACHE / "synthetic")
    else:
        clip = _clips(cfg, [args.clip_world], 1, args.seed)[0]
    net = build_training_net(cfg)
    obj = objective_config(cfg)
    res = overfit(net, clip, obj, args.steps, lr=args.lr, every=args.every, seed=args.seed,
                  ground_truth_poses=args.ground_truth_poses, on_measure=lambda r: print(json.dumps(r), flush=True),
                  dtype=cfg.train.dtype)
    return {"rung": "overfit", "config": args.config, "overrides": args.overrides, "clip": clip.source,
            "lr": args.lr, "ground_truth_poses": args.ground_truth_poses, "dtype": cfg.train.dtype,
            "machine": _machine(), **res.as_dict()}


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


# variant -> (run preset, None = --preset; overrides). The classical frontend runs its own preset: at the default
# selector cell (8) a 320x96 image offers it only ~30 patches, too few for its two-view initialisation.
TRACK_VARIANTS: dict[str, tuple[str | None, list[str]]] = {
    "ours": (None, ["frontend.kind=dinovo"]),
    "ours_random": (None, ["frontend.kind=dinovo", "frontend.selector=random"]),
    "ours_wo_depth": (None, ["frontend.kind=dinovo", "frontend.learned.depth_prior=false"]),
    "classical": ("default", ["frontend.kind=classical", "frontend.selector_cell=4"]),
    # the learned frontend's geometry with every flow right (frontend/oracle.py): what the preset can reach
    "oracle": (None, []),
}


def _run_oracle(data: Path, preset: str) -> dict:
    from frontend_oracle_accuracy import run_preset  # this script's folder is on sys.path (run as a script)

    r = run_preset(preset, data, [])
    return {"status": "ok", "initialized": True, "frames": r["frames"], "keyframes": r["keyframes"],
            "ate_rmse_m": r["ate_rmse_m"], "path_length_m": r["path_length_m"],
            "ate_percent_of_path": r["ate_percent_of_path"], "fps": r["frames"] / r["wall_s"]}


def _run_drive(data: Path, out: Path, preset: str, overrides: list[str], weights: Path | None,
               threads: int) -> dict:
    import subprocess

    cmd = [sys.executable, "-m", "dinovo_slam.cli", "run", str(data), "-c", preset, "--out", str(out),
           "--set", f"runtime.threads={threads}"]
    cmd += [a for o in overrides for a in ("--set", o)]
    if weights is not None and "frontend.kind=dinovo" in overrides:
        cmd += ["--weights", str(weights)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        return {"status": "failed", "returncode": proc.returncode, "stderr": proc.stderr[-1500:]}
    m = json.loads((out / "latest" / "metrics.json").read_text())
    return {k: m.get(k) for k in ("status", "initialized", "frames", "keyframes", "ate_rmse_m", "path_length_m",
                                  "ate_percent_of_path", "fps")}


def cmd_track(args: argparse.Namespace) -> dict:
    cfg = _config(args)
    roots = synthetic_sequences([f"{args.world}:{args.frames}:{s}" for s in args.seeds], CACHE / "synthetic",
                                cfg.train.synthetic_size)
    rows = []
    for seed, root in zip(args.seeds, roots):
        for name in args.variants:
            out = CACHE / "track" / f"{name}-s{seed}"
            preset, overrides = TRACK_VARIANTS[name]
            if name == "oracle":
                result = _run_oracle(root, preset or args.preset)
            else:
                result = _run_drive(root, out, preset or args.preset, overrides + args.run_overrides, args.weights,
                                    args.threads[0])
            row = {"variant": name, "seed": seed, **result}
            rows.append(row)
            print(json.dumps(row), flush=True)
    summary = {}
    for name in args.variants:
        pct = [r["ate_percent_of_path"] for r in rows if r["variant"] == name and r.get("ate_percent_of_path")
               is not None]
        fps = [r["fps"] for r in rows if r["variant"] == name and r.get("fps") is not None]
        summary[name] = {"runs": sum(r["variant"] == name for r in rows), "evaluated": len(pct),
                         "ate_percent_mean": round(sum(pct) / len(pct), 3) if pct else None,
                         "ate_percent_max": round(max(pct), 3) if pct else None,
                         "fps_mean": round(sum(fps) / len(fps), 2) if fps else None}
    return {"rung": "track", "weights": str(args.weights), "preset": args.preset, "seeds": args.seeds,
            "size": list(cfg.train.synthetic_size), "machine": _machine(), "summary": summary, "rows": rows}


def cmd_features(args: argparse.Namespace) -> dict:
    from dinovo_slam.frontend.weights import build_net, load_net
    from dinovo_slam.train.match_quality import chance_rate, hit_rates, image_patch_features, network_features

    cfg = _config(args)
    clips = _clips(cfg, [f"{args.world}:{args.frames}:{s}" for s in args.seeds], args.clips_per_drive, 0)
    trained = load_net(args.weights, "dinovo")
    torch.manual_seed(args.seed)
    untrained = build_net("dinovo", trained.net_config)
    rates = {"trained": hit_rates(network_features(trained), clips),
             "untrained": hit_rates(network_features(untrained), clips),
             "image_3x3_patches": hit_rates(image_patch_features, clips)}
    for name, r in rates.items():
        print(name, json.dumps({f"gap {g}": round(v, 4) for g, v in r.items()}), flush=True)
    return {"rung": "features", "weights": str(args.weights), "seeds": args.seeds, "clips": len(clips),
            "chance": round(chance_rate(), 4), "machine": _machine(),
            "hit_rate": {n: {str(g): round(v, 4) for g, v in r.items()} for n, r in rates.items()}}


def cmd_operator(args: argparse.Namespace) -> dict:
    import numpy as np

    from frontend_oracle_accuracy import evaluate_trajectory  # this script's folder is on sys.path

    from dinovo_slam.config import DataConfig
    from dinovo_slam.data import open_sequence
    from dinovo_slam.frontend import build_frontend
    from dinovo_slam.frontend.oracle import OracleUpdate
    from dinovo_slam.train.ladder import along_flow_bias, spearman

    cfg = load_config(args.preset, [f"frontend.learned.weights={args.weights}", "runtime.device=cpu",
                                    *args.run_overrides])
    root = synthetic_sequences([f"{args.world}:{args.frames}:{args.seeds[0]}"], CACHE / "synthetic",
                               cfg.train.synthetic_size)[0]
    seq = open_sequence(root, DataConfig(multiple=4))
    frames = {f.index: f for f in seq.frames()}
    torch.manual_seed(cfg.runtime.seed)
    fe = build_frontend(cfg.frontend, seq.intrinsics, "cpu", cfg.runtime.seed)
    oracle = OracleUpdate(fe, frames)
    rows: list[tuple] = []
    # each edge's last measurement (the target it had when it left the window): its error and true flow
    last: dict[tuple[int, int], np.ndarray] = {}
    centres: list[torch.Tensor] = []
    reproject = fe._reproject

    def reproject_noted(*a, **k):
        out = reproject(*a, **k)
        centres[:] = [out[0][:, fe.P // 2, fe.P // 2].float()]
        return out

    fe._reproject = reproject_noted

    class Probe(torch.nn.Module):  # the network's update, with the oracle's answer for the same edges noted
        def __init__(self, real: torch.nn.Module) -> None:
            super().__init__()
            self.real = real

        def forward(self, net, inp, corr, host, target, patch):
            out = self.real(net, inp, corr, host, target, patch)
            _, true, ok = oracle(net, inp, corr, host, target, patch)
            rows.append((out[1].float().numpy(), true.numpy(), ok.numpy()[:, 0] > 0,
                         out[2].float().mean(-1).numpy(), (target - host).abs().numpy()))
            host_xy = torch.as_tensor(fe.graph.p_xy[fe.graph.rows(patch.numpy())]).float()
            error, flow = (out[1].float() - true).numpy(), (centres[0] + true - host_xy).numpy()
            w = out[2].float().mean(-1, keepdim=True).numpy()
            i = np.flatnonzero(ok.numpy()[:, 0] > 0)
            last.update(zip(zip(patch.numpy()[i].tolist(), target.numpy()[i].tolist()), np.c_[error, flow, w][i]))
            return out

    fe.net.update = Probe(fe.net.update)
    for k in sorted(frames):
        fe.track(frames[k])
    fe.finish()
    m = evaluate_trajectory(fe.trajectory_wc(), frames)
    pred, true, ok, weight, gap = (np.concatenate([r[k] for r in rows]) for k in range(5))
    keep = ok & (gap > 0)
    pred, true, weight, gap = pred[keep], true[keep], weight[keep], gap[keep]
    err, mag, pm = (np.linalg.norm(x, axis=1) for x in (pred - true, true, pred))
    cos = (pred * true).sum(1) / np.maximum(mag * pm, 1e-9)
    med = lambda x: round(float(np.median(x)), 3) if x.size else None  # noqa: E731
    by_size = {f"{lo}-{hi}": {"edges": int(s.sum()), "error_median": med(err[s]), "cos_median": med(cos[s]),
                              "magnitude_ratio_median": med(pm[s] / np.maximum(mag[s], 1e-9))}
               for lo, hi in ((0, 0.5), (0.5, 1), (1, 2), (2, 4), (4, 8), (8, 1000))
               for s in [(mag >= lo) & (mag < hi)]}
    by_gap = {str(g): {"edges": int(s.sum()), "error_median": med(err[s]), "true_median": med(mag[s]),
                       "cos_median": med(cos[s])} for g in range(1, 5) for s in [gap == g]}
    bias = along_flow_bias(np.stack(list(last.values())))
    out = {"rung": "operator", "weights": str(args.weights), "preset": args.preset, "seed": args.seeds[0],
           "ate_percent_of_path": round(100 * m.ate_rmse_m / m.path_length_m, 3), "edges": int(keep.sum()),
           "cos_median": med(cos), "magnitude_ratio_median": med(pm / np.maximum(mag, 1e-9)),
           "error_median": med(err), "true_correction_median": med(mag),
           "weight_error_spearman": round(spearman(weight, err), 4), "by_true_size": by_size, "by_gap": by_gap,
           "final_measurement_along_flow": bias, "machine": _machine()}
    print(json.dumps({k: out[k] for k in ("ate_percent_of_path", "cos_median", "magnitude_ratio_median",
                                          "error_median", "true_correction_median", "weight_error_spearman")}))
    print(json.dumps({"final_measurement_along_flow": bias}))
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
                with autocast(t.dtype, "cpu"):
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
            "dtype": t.dtype,
            "clip_length": t.clip_length, "update_steps": t.update_steps, "patches_per_frame": t.patches_per_frame,
            "size": list(t.synthetic_size), "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="rung", required=True)
    for name in ("overfit", "generalise", "speed", "track", "features", "operator"):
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
            p.add_argument("--smallest", action="store_true",
                           help="the smallest configuration (dinovo_slam.train.ladder.SMALLEST) and its clip")
            p.add_argument("--ground-truth-poses", action="store_true",
                           help="every pose given (the structure-only phase): the update operator and depths only")
        if name == "generalise":
            p.add_argument("--weights", type=Path, required=True)
            p.add_argument("--world", default="driving_loop")
            p.add_argument("--frames", type=int, default=150)
            p.add_argument("--seeds", type=int, nargs="+", default=[201, 202, 203])
            p.add_argument("--clips-per-drive", type=int, default=6)
        if name == "speed":
            p.add_argument("--steps", type=int, default=3)
        if name in ("features", "operator"):
            p.add_argument("--weights", type=Path, required=True)
            p.add_argument("--world", default="driving_loop")
            p.add_argument("--frames", type=int, default=150)
            p.add_argument("--seeds", type=int, nargs="+", default=[201, 202, 203])
        if name == "features":
            p.add_argument("--clips-per-drive", type=int, default=6)
        if name == "operator":
            p.add_argument("--preset", default="cpu_tiny", help="the run preset of the learned frontend")
            p.add_argument("--run-set", dest="run_overrides", action="append", default=[],
                           help="an override of the run preset (KEY=VALUE)")
        if name == "track":
            p.add_argument("--weights", type=Path, required=True)
            p.add_argument("--preset", default="cpu_tiny", help="the run preset of the learned frontend")
            p.add_argument("--world", default="driving_loop")
            p.add_argument("--frames", type=int, default=150)
            p.add_argument("--seeds", type=int, nargs="+", default=[201, 202, 203])
            p.add_argument("--variants", nargs="+", default=list(TRACK_VARIANTS), choices=list(TRACK_VARIANTS))
            p.add_argument("--run-set", dest="run_overrides", action="append", default=[],
                           help="an override for every `dinovo run` (KEY=VALUE)")
    args = ap.parse_args()
    if args.rung != "speed":
        torch.set_num_threads(args.threads[0])
    out = {"overfit": cmd_overfit, "generalise": cmd_generalise, "speed": cmd_speed,
           "track": cmd_track, "features": cmd_features, "operator": cmd_operator}[args.rung](args)
    path = args.json or RESULTS / f"learning_ladder_{args.rung}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps({k: v for k, v in out.items() if k not in ("history", "rows")}))


if __name__ == "__main__":
    main()
