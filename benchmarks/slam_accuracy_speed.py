"""End-to-end SLAM benchmark: ATE, frames/s, backend time per keyframe, peak memory.

Runs `dinovo run` (each in its own process, so peak memory is per run) on the KITTI subset in
../shared/datasets (skipped when absent) and on synthetic worlds rendered with `dinovo synth`, prints one
line per run and writes benchmarks/results/slam.json.

    .venv/bin/python benchmarks/slam_accuracy_speed.py                 # KITTI subset + driving_loop (600 frames)
    .venv/bin/python benchmarks/slam_accuracy_speed.py --frames 200 --worlds driving_loop indoor_sweep
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "datasets"
DINOVO = [sys.executable, "-m", "dinovo_slam.cli"]


def run_one(name: str, data: Path, out: Path, overrides: list[str]) -> dict:
    cmd = DINOVO + ["run", str(data), "--out", str(out)] + [a for o in overrides for a in ("--set", o)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        return {"name": name, "status": "failed", "returncode": proc.returncode, "stderr": proc.stderr[-2000:]}
    metrics = json.loads((out / "latest" / "metrics.json").read_text())
    backend = metrics.get("backend_stats", {})
    keyframes = max(1, int(metrics.get("keyframes") or 1))
    row = {
        "name": name, "status": metrics.get("status"), "frames": metrics.get("frames"),
        "keyframes": metrics.get("keyframes"), "ate_rmse_m": metrics.get("ate_rmse_m"),
        "path_length_m": metrics.get("path_length_m"), "ate_percent_of_path": metrics.get("ate_percent_of_path"),
        "fps": metrics.get("fps"), "wall_s_process": wall, "peak_rss_mb": metrics.get("peak_rss_mb"),
        "backend_update_ms_mean": backend.get("update_ms_mean"), "backend_update_ms_max": backend.get("update_ms_max"),
        "backend_ms_per_keyframe": 1000.0 * backend.get("update_s_total", 0.0) / keyframes,
        "initialized": metrics.get("initialized"), "overrides": overrides,
    }
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worlds", nargs="*", default=["driving_loop"])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "bench")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "slam.json")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()

    rows = []
    kitti = SHARED / "kitti_odometry_subset"
    if kitti.is_dir():
        rows.append(run_one("kitti_06_subset", kitti, args.work / "kitti", args.overrides))
        print(json.dumps(rows[-1]), flush=True)
    euroc = SHARED / "euroc_V1_01_easy_head"
    if euroc.is_dir():
        rows.append(run_one("euroc_V1_01_easy_head", euroc, args.work / "euroc", args.overrides))
        print(json.dumps(rows[-1]), flush=True)
    for world in args.worlds:
        seq_root = args.work / "worlds" / f"{world}-{args.frames}-s{args.seed}"
        seq = seq_root / "sequences" / "00"
        if not (seq / "times.txt").is_file():
            subprocess.run(DINOVO + ["synth", world, str(seq_root), "--frames", str(args.frames),
                                     "--seed", str(args.seed)], check=True)
        rows.append(run_one(f"{world}_{args.frames}", seq, args.work / world, args.overrides))
        print(json.dumps(rows[-1]), flush=True)

    result = {"machine": {"cpu": platform.processor() or platform.machine(), "cores": psutil.cpu_count(),
                          "memory_gb": round(psutil.virtual_memory().total / 2**30, 1),
                          "python": platform.python_version()},
              "date": time.strftime("%Y-%m-%d %H:%M:%S"), "runs": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
