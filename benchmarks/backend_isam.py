"""Cost of the iSAM2 backend under the frontend's hand-over, on a long synthetic trajectory.

    .venv/bin/python benchmarks/backend_isam.py [--frames 300] [--patches 100] [--lifetime 13] [--bad-frames 40]

1. "by_host" (what the frontend emits): each keyframe batch holds one frame's patches with all their edges
   (to the next lifetime-1 frames): new landmarks connected to existing poses. Timed per batch.
2. "incremental" (the pattern to avoid), a few frames only: every frame adds one observation to each landmark
   of the last frames, i.e. factors on landmarks already in the graph; compared with the first frames of 1.
Writes benchmarks/results/backend_isam.json.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from dinovo_slam.backend import IsamBackend  # noqa: E402
from dinovo_slam.backend.simulate import simulate_handover  # noqa: E402
from dinovo_slam.config import BackendConfig  # noqa: E402


def summary(seconds: list[float]) -> dict:
    t = np.asarray(seconds) * 1e3
    return dict(mean_ms=float(t.mean()), median_ms=float(np.median(t)), max_ms=float(t.max()),
                p90_ms=float(np.percentile(t, 90)), total_s=float(t.sum() / 1e3), batches=int(t.size))


def run(sim, cfg: BackendConfig, depth_relative: bool = True) -> tuple[dict, IsamBackend]:
    be = IsamBackend(cfg, sim.intrinsics)
    be.depth_relative_landmark_threshold = depth_relative
    walls, per_batch_edges = [], []
    for b in sim.batches:
        t0 = time.perf_counter()
        idx = be.add(b)
        if idx:
            walls.append(time.perf_counter() - t0)
            per_batch_edges.append(b.num_edges)
    be.flush()
    updates = be.update_times
    st = be.stats()
    ate = float(np.sqrt(np.mean([np.sum((be.pose_wc(f)[:3, 3] - sim.poses_wc[f][:3, 3]) ** 2)
                                 for f in be.frame_ids()])))
    out = dict(add_wall=summary(walls), isam_update=summary(updates),
               python_planning_ms_mean=float((np.sum(walls) - np.sum(updates)) / len(walls) * 1e3),
               edges_per_batch_mean=float(np.mean(per_batch_edges)), factors=st["factors"],
               landmarks=st["landmarks"], frames=st["frames"], patches_pending=st["patches_pending"],
               failures=st["failures"], ate_rmse_incremental=ate, seconds_per_batch=[float(s) for s in updates])
    return out, be


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--patches", type=int, default=100)
    ap.add_argument("--lifetime", type=int, default=13, help="frames that see a patch, host included")
    ap.add_argument("--noise", type=float, default=0.5, help="pixel noise sigma")
    ap.add_argument("--bad-frames", type=int, default=40, help="frames of the incremental pattern")
    ap.add_argument("--refine", type=int, default=1, help="full Gauss-Newton iterations timed at the end")
    ap.add_argument("--uniform-frames", type=int, default=0,
                    help="also time this many keyframes with one relinearisation threshold for poses and landmarks")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "backend_isam.json")
    args = ap.parse_args()

    cfg = BackendConfig()
    # guesses as a frontend's window BA would hand them over: a few mm / 0.1 degree, inverse depth within 2 %
    common = dict(pixel_noise=args.noise, weight_range=(0.5, 1.0), depth_range=(8.0, 40.0), step=0.2,
                  guess_rot_sigma=0.002, guess_trans_sigma=0.005, inv_depth_noise=0.02, seed=args.seed)
    t0 = time.perf_counter()
    sim = simulate_handover(args.frames, args.patches, args.lifetime, **common)
    sim_s = time.perf_counter() - t0
    obs = np.mean([1 + int(np.sum(b.patch_ids == p)) for b in sim.batches for p in b.new_patch_ids])
    print(f"scene: {args.frames} keyframes, {args.patches} patches/frame, seen from {obs:.1f} frames on average "
          f"(host included), {sim.num_edges} edges, pixel noise {args.noise} px (simulated in {sim_s:.1f} s)")

    good, be = run(sim, cfg)
    g = good["isam_update"]
    print(f"by_host  : iSAM2 update per keyframe batch mean {g['mean_ms']:.1f} ms, median {g['median_ms']:.1f} ms, "
          f"max {g['max_ms']:.1f} ms, total {g['total_s']:.2f} s; add() incl. Python planning mean "
          f"{good['add_wall']['mean_ms']:.1f} ms; {good['factors']} factors, {good['landmarks']} landmarks, "
          f"ATE {good['ate_rmse_incremental']:.4f}")
    k = 10
    first, last = np.mean(good["seconds_per_batch"][:k]) * 1e3, np.mean(good["seconds_per_batch"][-k:]) * 1e3
    print(f"           first {k} batches {first:.1f} ms, last {k} batches {last:.1f} ms")

    refine = {}
    if args.refine:
        be2 = be
        t0 = time.perf_counter()
        be2.refine(args.refine)
        refine_s = time.perf_counter() - t0
        ate = float(np.sqrt(np.mean([np.sum((be2.pose_wc(f)[:3, 3] - sim.poses_wc[f][:3, 3]) ** 2)
                                     for f in be2.frame_ids()])))
        refine = dict(iterations=args.refine, seconds=refine_s, ate_rmse_after=ate)
        print(f"refine({args.refine}) of the whole graph: {refine_s:.2f} s, ATE {ate:.4f}")

    bad_sim = simulate_handover(args.bad_frames, args.patches, args.lifetime, pattern="incremental", **common)
    bad, _ = run(bad_sim, cfg)
    n = len(bad["seconds_per_batch"])
    same = summary(good["seconds_per_batch"][:n])
    b = bad["isam_update"]
    print(f"incremental ({args.bad_frames} frames): mean {b['mean_ms']:.1f} ms, median {b['median_ms']:.1f} ms, "
          f"max {b['max_ms']:.1f} ms per frame, vs by_host over its first {n} batches mean {same['mean_ms']:.1f} ms "
          f"({b['mean_ms'] / max(same['mean_ms'], 1e-9):.0f}x)")

    uniform = {}
    if args.uniform_frames:
        n = args.uniform_frames
        u, _ = run(simulate_handover(n, args.patches, args.lifetime, **common), cfg, depth_relative=False)
        r, _ = run(simulate_handover(n, args.patches, args.lifetime, **common), cfg, depth_relative=True)
        uniform = dict(frames=n, uniform=u["isam_update"], depth_relative=r["isam_update"])
        print(f"relinearisation threshold over {n} keyframes: one threshold {u['isam_update']['mean_ms']:.1f} ms "
              f"mean / {u['isam_update']['max_ms']:.0f} ms max; depth-relative for landmarks "
              f"{r['isam_update']['mean_ms']:.1f} ms mean / {r['isam_update']['max_ms']:.0f} ms max")

    result = dict(
        machine=dict(python=platform.python_version(), processor=platform.processor() or platform.machine()),
        config=cfg.model_dump(), args={k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        scene={k: list(v) if isinstance(v, tuple) else v for k, v in common.items()},
        observations_per_patch_mean=float(obs), edges=int(sim.num_edges),
        by_host=good, refine=refine,
        incremental=dict(bad, by_host_same_frames=same), relinearisation_threshold=uniform,
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
