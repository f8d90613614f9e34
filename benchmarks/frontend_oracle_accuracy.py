"""What a preset's graph costs in accuracy, with the network taken out: the learned frontend driven by the
ground-truth flow oracle (frontend/oracle.py) on a synthetic drive, ATE (Sim(3)) of its own trajectory.

Random weights cannot say how accurate a trained frontend is; this says how much accuracy the geometry of
each preset (patches, lifetime, windows) keeps when every flow is right. Patch selection uses an untrained
(tiny) network's prior map, the same for every preset.

    .venv/bin/python benchmarks/frontend_oracle_accuracy.py                        # default vs cpu, 616x196
    .venv/bin/python benchmarks/frontend_oracle_accuracy.py --presets default cpu --frames 120
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from frontend_speed import RESULTS, render  # noqa: E402  (the same cached synthetic drive)


def evaluate_trajectory(traj: dict, frames: dict):
    """ATE (Sim(3)) of a finished frontend's trajectory (`trajectory_wc()`: frame -> T_wc) against the ground
    truth of the frames it tracked."""
    from dinovo_slam.evaluation import evaluate
    from dinovo_slam.trajectory import Trajectory

    ids = sorted(traj)
    return evaluate(Trajectory(np.array(ids, float), np.stack([traj[i] for i in ids])),
                    Trajectory(np.array(ids, float), np.stack([frames[i].pose_wc for i in ids])))


def run_preset(preset: str, seq_dir: Path, overrides: list[str]) -> dict:
    import torch

    from dinovo_slam.config import DataConfig, load_config
    from dinovo_slam.data import open_sequence
    from dinovo_slam.frontend import build_frontend
    from dinovo_slam.frontend.oracle import install_oracle

    cfg = load_config(preset, ["frontend.kind=dinovo", "frontend.learned.weights=random", "frontend.learned.net=tiny",
                               "runtime.device=cpu", *overrides])
    torch.manual_seed(cfg.runtime.seed)
    seq = open_sequence(seq_dir, DataConfig(multiple=4))
    frames = {f.index: f for f in seq.frames()}
    fe = build_frontend(cfg.frontend, seq.intrinsics, "cpu", cfg.runtime.seed)
    install_oracle(fe, frames)
    t0 = time.perf_counter()
    for k in sorted(frames):
        fe.track(frames[k])
    stats = fe.stats()
    fe.finish()
    traj = fe.trajectory_wc()
    m = evaluate_trajectory(traj, frames)
    return {"preset": preset, "ate_rmse_m": m.ate_rmse_m, "path_length_m": m.path_length_m,
            "ate_percent_of_path": 100.0 * m.ate_rmse_m / m.path_length_m, "frames": len(traj),
            "keyframes": len(fe.keyframe_poses_wc()), "edges_per_update_mean": stats["edges_per_update_mean"],
            "patches_per_frame": cfg.frontend.patches_per_frame, "wall_s": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="*", default=["default", "cpu"])
    ap.add_argument("--height", type=int, default=196)
    ap.add_argument("--width", type=int, default=616)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--out", type=Path, default=RESULTS / "frontend_oracle_accuracy.json")
    args = ap.parse_args()
    seq_dir = render(args.width, args.height, args.frames, args.seed)
    rows = []
    for preset in args.presets:
        rows.append(run_preset(preset, seq_dir, args.overrides))
        print(json.dumps(rows[-1]), file=sys.stderr)
    result = {"benchmark": "frontend_oracle_accuracy", "height": args.height, "width": args.width,
              "frames": args.frames, "runs": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
