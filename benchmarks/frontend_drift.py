"""Where a run drifts: scale and turn bias over windows of the drive, without loop closure (issue "Globally
consistent maps": the map's error after one loop at the end is the drift the loop redistributes).

For each `driving_loop` seed (cached like benchmarks/map_export.py): `dinovo run -c PRESET` (default `kitti`,
no loops), then over windows of W frames: the estimated path length / the true one (after one scale for the
whole run), and for windows that turn more than MIN_TURN_DEG the estimated turn minus the true one, about the
true axis (positive: over-rotated). Summary per run: scale of the first and last window, their ratio (the
drift over the drive), and the mean turn bias. Prints a table and writes benchmarks/results/frontend_drift.json.

    .venv/bin/python benchmarks/frontend_drift.py --seeds 0 42 44
    .venv/bin/python benchmarks/frontend_drift.py --seeds 44 --set frontend.motion_damping=0.0 --tag damping0
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from map_export import add_drive_arguments, cli, render  # noqa: E402

from dinovo_slam.trajectory import read_kitti, read_trajectory  # noqa: E402

MIN_TURN_DEG = 10.0


def windows(est_wc: np.ndarray, gt_wc: np.ndarray, w: int) -> list[dict]:
    """Per window [a, a + w): scale ratio (est/true path, after one global scale) and the turn bias."""
    step_e = np.linalg.norm(np.diff(est_wc[:, :3, 3], axis=0), axis=1)
    step_g = np.linalg.norm(np.diff(gt_wc[:, :3, 3], axis=0), axis=1)
    s0 = step_g.sum() / max(step_e.sum(), 1e-12)
    rows = []
    for a in range(0, len(est_wc) - w, w):
        b = a + w
        r_e = (np.linalg.inv(est_wc[a]) @ est_wc[b])[:3, :3]
        r_g = (np.linalg.inv(gt_wc[a]) @ gt_wc[b])[:3, :3]
        v_g = Rotation.from_matrix(r_g).as_rotvec()
        turn = float(np.degrees(np.linalg.norm(v_g)))
        row = {"first": a, "last": b, "scale": float(s0 * step_e[a:b].sum() / max(step_g[a:b].sum(), 1e-12)),
               "turn_deg": turn, "turn_bias_deg": None}
        if turn > MIN_TURN_DEG:  # the error rotation about the true axis: no wrap at 180 degrees
            axis = v_g / np.linalg.norm(v_g)
            row["turn_bias_deg"] = float(np.degrees(Rotation.from_matrix(r_g.T @ r_e).as_rotvec() @ axis))
        rows.append(row)
    return rows


def one_seed(seed: int, args: argparse.Namespace) -> dict:
    world = render(seed, args.frames, args.size, args.work)
    seq = world / "sequences" / "00"
    out = args.work / "runs" / f"{world.name}_{args.preset}_{args.tag}"
    t0 = time.perf_counter()
    cli("run", str(seq), "-c", args.preset, "--out", str(out), "--set", "output.save_plot=false",
        "--set", "output.map_accuracy=false", *[a for o in args.overrides for a in ("--set", o)])
    run_dir = (out / "latest").resolve()
    metrics = json.loads((run_dir / "metrics.json").read_text())
    est = read_trajectory(run_dir / "trajectory_tum.txt")
    gt = read_kitti(world / "poses" / "00.txt", seq / "times.txt")
    rows = windows(est.poses, gt.poses[: len(est.poses)], args.window)
    biases = [r["turn_bias_deg"] for r in rows if r["turn_bias_deg"] is not None]
    return {"seed": seed, "run_dir": str(run_dir), "run_s": time.perf_counter() - t0,
            "ate_rmse_m": metrics.get("ate_rmse_m"), "ate_percent_of_path": metrics.get("ate_percent_of_path"),
            "scale_first": rows[0]["scale"], "scale_last": rows[-1]["scale"],
            "scale_drift": rows[-1]["scale"] / rows[0]["scale"],
            "turn_bias_mean_deg": float(np.mean(biases)) if biases else None,
            "turn_bias_max_deg": float(np.max(np.abs(biases))) if biases else None, "windows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_drive_arguments(ap, seeds=[0, 42, 44], preset="kitti")
    ap.add_argument("--window", type=int, default=25)
    ap.add_argument("--tag", default="base", help="names the run folders (keep runs of other settings apart)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "frontend_drift.json")
    args = ap.parse_args()
    runs = []
    for seed in args.seeds:
        r = one_seed(seed, args)
        runs.append(r)
        print(f"seed {seed:>3}  ATE {r['ate_rmse_m']:.3f} m  scale {r['scale_first']:.3f} -> {r['scale_last']:.3f} "
              f"(x{r['scale_drift']:.3f})  turn bias mean {r['turn_bias_mean_deg']:+.3f} deg, "
              f"max |{r['turn_bias_max_deg']:.3f}| deg", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "preset": args.preset,
                                    "overrides": args.overrides, "window": args.window, "runs": runs},
                                   indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
