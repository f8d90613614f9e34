"""Speed and memory of the learned frontend (frames/s, per-stage breakdown, peak memory).

Renders a synthetic drive (driving_loop) at HxW once into a cache folder, feeds it frame by frame to the
frontend the config builds (random weights unless --weights), and prints one JSON line LAST, also
written to benchmarks/results/frontend_speed_<config>_<device>[_memory].json.

    .venv/bin/python benchmarks/frontend_speed.py --config cpu --frames 60             # the CPU preset
    .venv/bin/python benchmarks/frontend_speed.py --config default --frames 30         # the default preset
    .venv/bin/python benchmarks/frontend_speed.py --config cpu --memory --frames 1000  # memory over 1000 frames
    .venv/bin/python benchmarks/frontend_speed.py --device cuda --config default

Stages: backbone (ViT), heads (DPT fusion heads), selector, correlation, update (operator), ba; on CUDA
each stage ends with torch.cuda.synchronize. fps counts every frame after the first `--warmup` ones.
--memory cycles forwards and backwards through a rendered clip (continuous motion, no jump), records the
RSS (CPU) or allocated GPU memory every 50 frames and reports the peak and the growth after the window
has filled (frame 200 onwards). The frontend's ATE (Sim(3), its own trajectory, no backend) is reported
too; with random weights it only says the run completed, not how well a trained network tracks.
"""
from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
CACHE = ROOT / "runs" / "bench_cache"
WORLD = "driving_loop"
MEMORY_EVERY = 50
MEMORY_FILLED_AT = 200  # frames after which the window is full and memory must stay flat
MEMORY_CLIP = 120  # rendered frames the memory run cycles through


def render(width: int, height: int, frames: int, seed: int) -> Path:
    from dinovo_slam.synth import render_world

    out = CACHE / f"{WORLD}_{width}x{height}_{frames}_s{seed}"
    seq = out / "sequences" / "00"
    done = seq / "frames.done"
    if not done.exists():
        print(f"rendering {WORLD} {width}x{height}, {frames} frames into {out} ...", file=sys.stderr)
        seq = render_world(WORLD, out, frames=frames, seed=seed, width=width, height=height)
        done.write_text("ok")
    return seq


def frame_order(n_clip: int, n_frames: int, ping_pong: bool) -> list[int]:
    """Clip indices for n_frames frames: straight through, or forwards-backwards cycles (no jumps)."""
    if not ping_pong:
        return list(range(min(n_clip, n_frames)))
    cycle = list(range(n_clip)) + list(range(n_clip - 2, 0, -1))
    return [cycle[k % len(cycle)] for k in range(n_frames)]


def memory_mb(device: str) -> float:
    if device == "cuda":
        import torch

        return torch.cuda.memory_allocated() / 2**20
    return psutil.Process().memory_info().rss / 2**20


def out_path(args: argparse.Namespace) -> Path:
    out = args.out or RESULTS / f"frontend_speed_{Path(args.config).stem}_{args.device}" \
        f"{'_memory' if args.memory else ''}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="cpu", help="preset name or YAML file (default: cpu)")
    ap.add_argument("--height", type=int, default=196)
    ap.add_argument("--width", type=int, default=616)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--weights", default="random", help="checkpoint file, or random (default)")
    ap.add_argument("--threads", type=int, default=None, help="torch and OpenCV threads (default: what `dinovo run` "
                                                              "takes for the config: runtime.threads, 0 = all cores "
                                                              "but one for the map worker)")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--memory", action="store_true", help="memory run (default 1000 frames if --frames < 200)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="KEY=VALUE config override")
    ap.add_argument("--out", type=Path, default=None, help="JSON file (default under benchmarks/results)")
    args = ap.parse_args()

    import torch

    from dinovo_slam.config import DataConfig, load_config
    from dinovo_slam.data import open_sequence
    from dinovo_slam.evaluation import evaluate
    from dinovo_slam.frontend import build_frontend
    from dinovo_slam.pipeline import frontend_threads, seed_everything
    from dinovo_slam.trajectory import Trajectory
    from dinovo_slam.types import Frame

    frames = max(args.frames, 1000) if args.memory and args.frames < MEMORY_FILLED_AT else args.frames
    # a classical preset (default) is measured with its settings and the learned frontend
    kind = [] if load_config(args.config).frontend.kind != "classical" else ["frontend.kind=dinovo"]
    overrides = [*kind, f"frontend.learned.weights={args.weights}", f"runtime.device={args.device}"]
    if args.weights == "random":
        # an untrained operator's flow says nothing about motion: keep every frame during initialisation, and
        # keep every keyframe (random poses barely move, so keyframe removal would shrink the graph far below
        # the full window a moving camera gives: speed and memory are measured on the full window)
        overrides += ["frontend.learned.init_min_flow=0", "frontend.learned.keyframe_thresh=0"]
    overrides += args.overrides
    if args.threads is not None:
        overrides.append(f"runtime.threads={args.threads}")
    cfg = load_config(args.config, overrides)
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("--device cuda: no CUDA device available")
    # the thread policy of `dinovo run` (runtime.threads; 0 leaves one core to the map worker process), so that
    # the figure is the one a run gets. Measured here (2 cores, torch/OpenMP/MKL/OpenCV default to 2 threads):
    # 0 with no worker = 2 threads, 4.56 fps; --threads 2 4.49; --threads 1 2.89 (also beside two nice-19 busy
    # loops: 4.35 / 4.21 / 2.97); the 0.96 fps for the default beside a compile did not reproduce
    seed_everything(cfg.runtime.seed, frontend_threads(cfg))

    clip = render(args.width, args.height, MEMORY_CLIP if args.memory else frames, args.seed)
    seq = open_sequence(clip, DataConfig(multiple=4))  # keep HxW (multiples of 4) as rendered
    clip_frames = list(seq.frames())
    if (clip_frames[0].image.shape[1], clip_frames[0].image.shape[0]) != (args.width, args.height):
        sys.exit(f"rendered frames are {clip_frames[0].image.shape[1::-1]}, expected {args.width}x{args.height}")
    order = frame_order(len(clip_frames), frames, ping_pong=args.memory)

    fe = build_frontend(cfg.frontend, seq.intrinsics, args.device, cfg.runtime.seed)
    if args.device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    samples: list[tuple[int, float]] = []
    times: list[float] = []
    warm_stats: dict | None = None
    t_all = time.perf_counter()
    for k, c in enumerate(order):
        src = clip_frames[c]
        frame = Frame(k, float(k), src.image, src.intrinsics, src.pose_wc, name=src.name)
        t0 = time.perf_counter()
        fe.track(frame)
        times.append(time.perf_counter() - t0)
        if k + 1 == args.warmup:
            warm_stats = dict(fe.stats())
        if args.memory and (k + 1) % MEMORY_EVERY == 0:
            samples.append((k + 1, memory_mb(args.device)))
            print(f"frame {k + 1}: {samples[-1][1]:.0f} MiB, {fe.stats()['edges_live']} edges", file=sys.stderr)
            # what an interrupted memory run leaves behind
            out_path(args).write_text(json.dumps({"partial": True, "frames_done": k + 1,
                                                  "memory_samples_mb": samples}) + "\n")
    stats = fe.stats()  # before finish(), which empties the window
    fe.finish()
    wall = time.perf_counter() - t_all

    timed = times[args.warmup:] or times
    n_timed = len(timed)
    stage_ms = {}
    for stage in ("backbone", "heads", "selector", "correlation", "update", "ba", "total"):
        before = (warm_stats or {}).get(f"{stage}_s", 0.0) if len(times) > args.warmup else 0.0
        stage_ms[stage] = 1000.0 * (stats.get(f"{stage}_s", 0.0) - before) / max(n_timed, 1)
    result = {
        "benchmark": "frontend_speed", "config": args.config, "kind": cfg.frontend.kind,
        "net": cfg.frontend.learned.net if cfg.frontend.learned.weights == "random" else cfg.frontend.learned.weights,
        "device": args.device, "dtype": cfg.frontend.learned.dtype, "threads": torch.get_num_threads(),
        "height": args.height, "width": args.width, "frames": len(order),
        "fps": n_timed / sum(timed), "wall_s": wall, "stage_ms_per_frame": stage_ms,
        "patches_per_frame": cfg.frontend.patches_per_frame, "patch_lifetime": cfg.frontend.patch_lifetime,
        "removal_window": cfg.frontend.removal_window, "optimization_window": cfg.frontend.optimization_window,
        "update_iters": cfg.frontend.update_iters, "edges_live_end": stats.get("edges_live"),
        "edges_per_update_mean": stats.get("edges_per_update_mean"),
        "keyframes_live_end": stats.get("keyframes_live"), "initialized": stats.get("initialized"),
        "host": platform.node(), "cpu_count": psutil.cpu_count(), "load_avg": list(psutil.getloadavg()),
        "overrides": args.overrides,
    }
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    if args.device == "cuda":
        result["cuda_max_allocated_mb"] = torch.cuda.max_memory_allocated() / 2**20
        result["gpu"] = torch.cuda.get_device_name()
    if samples:
        after = [m for f, m in samples if f >= MEMORY_FILLED_AT]
        result["memory_samples_mb"] = samples
        result["memory_peak_mb"] = max(m for _, m in samples)
        result["memory_growth_after_fill_mb"] = (after[-1] - after[0]) if len(after) >= 2 else None
    if not args.memory:
        traj = fe.trajectory_wc()
        ids = sorted(traj)
        gt = [clip_frames[order[i]].pose_wc for i in ids]
        if all(p is not None for p in gt) and stats.get("initialized"):
            try:
                m = evaluate(Trajectory(np.array(ids, float), np.stack([traj[i] for i in ids])),
                             Trajectory(np.array(ids, float), np.stack(gt)))
                result["ate_rmse_m"], result["path_length_m"] = m.ate_rmse_m, m.path_length_m
            except Exception as exc:  # noqa: BLE001 - a degenerate (e.g. static) estimate has no Sim(3) ATE
                result["ate_error"] = str(exc)
    out_path(args).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
