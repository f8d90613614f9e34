"""Real driving with turns, on the synthetic `city` world: ATE, scale drift, speed, against the naive
baselines (issue "Real driving").

For each seed: render `dinovo synth city` (cached under WORK/worlds; KITTI's camera by default, 1241x376),
run `dinovo run` with each preset (own process: its fps is end to end), and beside it, on the same frames,
the naive ORB two-frame odometry (benchmarks/naive_orb.py) and the constant-velocity straight line. Scale
drift is estimated / true path length over 50-frame windows after one Sim(3) alignment of the whole run.
Prints one line per run and writes benchmarks/results/city_turns.json.

    .venv/bin/python benchmarks/city_turns.py --seeds 201 202 203            # 500 frames, KITTI resolution
    .venv/bin/python benchmarks/city_turns.py --seeds 7 --frames 200 --size 640x192 --presets kitti kitti_loop
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import naive_orb  # noqa: E402

from dinovo_slam.evaluation import constant_velocity_ate, evaluate, window_scale_ratios  # noqa: E402
from dinovo_slam.trajectory import Trajectory, read_kitti  # noqa: E402

KITTI_CLIP = ROOT.parent / "shared" / "datasets" / "kitti_odometry_subset" / "sequences" / "06"


def render(seed: int, frames: int, size: str | None, work: Path) -> Path:
    out = work / "worlds" / f"city_{frames}_{seed}_{size or 'kitti'}"
    if not (out / "world.json").is_file():
        cmd = [sys.executable, "-m", "dinovo_slam.cli", "synth", "city", str(out), "--frames", str(frames),
               "--seed", str(seed)] + (["--size", size] if size else [])
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        print(f"rendered city seed {seed} ({frames} frames) in {time.perf_counter() - t0:.0f} s", flush=True)
    return out / "sequences" / "00"


def drift(est: Trajectory, gt: Trajectory) -> dict:
    m = evaluate(est, gt)
    ratios = window_scale_ratios(m.aligned_estimate.positions, gt.positions[: len(m.aligned_estimate.positions)])
    return {"ate_rmse_m": m.ate_rmse_m, "ate_percent_of_path": m.ate_percent_of_path,
            "path_length_m": m.path_length_m, "scale_ratio_min": float(np.nanmin(ratios)),
            "scale_ratio_max": float(np.nanmax(ratios)),
            "scale_drift_percent": float(100 * np.nanmax(np.abs(ratios - 1.0)))}


def run_slam(seq: Path, gt: Trajectory, preset: str, work: Path, overrides: list[str]) -> dict:
    out = work / "runs" / f"{seq.parents[1].name}_{preset}"
    cmd = [sys.executable, "-m", "dinovo_slam.cli", "run", str(seq), "-c", preset, "--out", str(out)]
    cmd += [a for o in overrides for a in ("--set", o)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        return {"status": "failed", "stderr": proc.stderr[-1500:]}
    run_dir = (out / "latest").resolve()
    metrics = json.loads((run_dir / "metrics.json").read_text())
    est = read_kitti(run_dir / "trajectory_kitti.txt", seq / "times.txt")
    row = {"status": metrics["status"], "fps": metrics["fps"], "run_dir": str(run_dir),
           "health": [h.get("status") for h in metrics.get("health", [])]}
    row.update(drift(est, gt))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[201, 202, 203])
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--size", default=None, help="WxH (default: the world's, KITTI's 1241x376)")
    ap.add_argument("--presets", nargs="+", default=["kitti"])
    ap.add_argument("--no-kitti-clip", action="store_true", help="skip the real KITTI 06 clip")
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "bench_city")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "city_turns.json")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    sequences = [(f"city seed {s}", render(s, args.frames, args.size, args.work)) for s in args.seeds]
    if not args.no_kitti_clip and KITTI_CLIP.is_dir():
        sequences.append(("KITTI 06 clip", KITTI_CLIP))
    rows = []
    for name, seq in sequences:
        gt = read_kitti(seq.parents[1] / "poses" / f"{seq.name}.txt", seq / "times.txt")
        world = seq.parents[1] / "world.json"
        turns = json.loads(world.read_text())["layout"].get("turns", []) if world.is_file() else []
        base = {"sequence": name, "frames": len(gt.positions), "turns_90": sum(abs(abs(t["angle_deg"]) - 90) < 1
                                                                              for t in turns)}
        for preset in args.presets:
            rows.append({**base, "method": f"dinovo {preset}", **run_slam(seq, gt, preset, args.work, args.overrides)})
            print(json.dumps(rows[-1]), flush=True)
        orb = naive_orb.run(seq, args.work / "naive_orb" / f"{seq.parents[1].name}.txt")
        est = Trajectory(gt.timestamps, np.stack(naive_orb_poses(orb["trajectory"])))
        rows.append({**base, "method": "naive ORB", "fps": orb["fps"], **drift(est, gt)})
        print(json.dumps(rows[-1]), flush=True)
        cv = constant_velocity_ate(gt.positions, gt.timestamps)
        rows.append({**base, "method": "constant velocity", "ate_rmse_m": cv,
                     "ate_percent_of_path": 100 * cv / rows[-1]["path_length_m"]})
        print(json.dumps(rows[-1]), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "frames": args.frames,
                                    "size": args.size or "1241x376", "overrides": args.overrides, "rows": rows},
                                   indent=2) + "\n")
    print(f"wrote {args.out}")


def naive_orb_poses(tum_path: str) -> list[np.ndarray]:
    from dinovo_slam.trajectory import read_tum

    return list(read_tum(tum_path).poses)


if __name__ == "__main__":
    main()
