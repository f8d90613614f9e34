"""Map accuracy of the raw map and of `dinovo export`, on `driving_loop` seeds (issue "Globally consistent
maps").

For each seed: render `dinovo synth driving_loop` (cached under WORK/worlds), run `dinovo run -c PRESET` in
its own process, `dinovo export` the run, and `dinovo eval-map` both the run's map.npz and export/map.ply
against the world's exact geometry. Prints one line per map and writes benchmarks/results/map_export.json
with every figure, the export's report (what was removed and why) and how many of the raw map's points
within 0.2 m the export keeps (the issue asks for at least half).

    .venv/bin/python benchmarks/map_export.py                          # demo world (seed 0), seeds 41 and 42
    .venv/bin/python benchmarks/map_export.py --seeds 43 44 --set backend.final_refine=0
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

TARGETS = {"median_m": 0.15, "p90_m": 0.6, "within_0.5": 0.80}  # the exported-map targets


def render(seed: int, frames: int, size: str, work: Path) -> Path:
    out = work / "worlds" / f"driving_loop_{frames}_{seed}_{size}"
    if not (out / "world.json").is_file():
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "dinovo_slam.cli", "synth", "driving_loop", str(out), "--frames",
                        str(frames), "--seed", str(seed), "--size", size], check=True, capture_output=True)
        print(f"rendered driving_loop seed {seed} in {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def add_drive_arguments(ap: argparse.ArgumentParser, seeds: list[int], preset: str) -> None:
    """The options every driving_loop benchmark takes: which worlds, which run, where runs are cached."""
    ap.add_argument("--seeds", type=int, nargs="+", default=seeds)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--size", default="640x192")
    ap.add_argument("--preset", default=preset)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "bench_map")


def cli(*args: str) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "dinovo_slam.cli", *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"dinovo {' '.join(args)} failed:\n{proc.stderr[-2000:]}")
    return proc


def eval_map(run_dir: Path, world: Path, map_file: Path | None = None) -> tuple[dict, np.ndarray]:
    """`dinovo eval-map`'s computation (its figures merged into metrics.json, its PNG written) and the map's
    per-point distances (for the share of the raw map's good points that the export keeps)."""
    from dinovo_slam.map_accuracy import run_and_record

    acc = run_and_record(run_dir, world, map_file)
    return acc.figures, np.asarray(acc.distances)


def one_seed(seed: int, args: argparse.Namespace) -> list[dict]:
    world = render(seed, args.frames, args.size, args.work)
    out = args.work / "runs" / f"{world.name}_{args.preset}"
    t0 = time.perf_counter()
    cli("run", str(world / "sequences" / "00"), "-c", args.preset, "--out", str(out),
        *[a for o in args.overrides for a in ("--set", o)])
    run_s = time.perf_counter() - t0
    run_dir = (out / "latest").resolve()
    cli("export", str(run_dir), *args.export_args)
    report = json.loads((run_dir / "export" / "export_ply.json").read_text())
    metrics = json.loads((run_dir / "metrics.json").read_text())
    raw, d_raw = eval_map(run_dir, world)
    exp, d_exp = eval_map(run_dir, world, run_dir / "export" / "map.ply")
    good_raw = int(np.sum(d_raw <= 0.2))
    base = {"seed": seed, "world": str(world), "run_dir": str(run_dir), "ate_rmse_m": metrics.get("ate_rmse_m"),
            "ate_percent_of_path": metrics.get("ate_percent_of_path"), "run_s": run_s,
            "loops": len(metrics.get("loop_closures") or []), "fps": metrics.get("fps")}
    rows = [{**base, **raw, "kind": "raw"},
            {**base, **exp, "kind": "export", "export_report": report,
             "kept_of_raw_within_0.2": int(np.sum(d_exp <= 0.2)) / max(good_raw, 1)}]
    e = rows[1]
    better = {k: (exp[k] < raw[k]) for k in ("median_m", "p90_m", "mean_m")}
    better.update({f"within_{t}": exp["fraction_within_m"][t] > raw["fraction_within_m"][t]
                   for t in raw["fraction_within_m"]})
    e["better_than_raw"] = better
    e["meets_targets"] = {"median_m": exp["median_m"] <= TARGETS["median_m"],
                          "p90_m": exp["p90_m"] <= TARGETS["p90_m"],
                          "within_0.5": exp["fraction_within_m"]["0.5"] >= TARGETS["within_0.5"],
                          "kept_half_of_good": e["kept_of_raw_within_0.2"] >= 0.5}
    return rows


def line(r: dict) -> str:
    f = r["fraction_within_m"]
    return (f"seed {r['seed']:>3} {r['kind']:<6} ATE {r['ate_rmse_m']:.3f} m  points {r['points']:>6}  "
            f"median {r['median_m']:.3f}  p90 {r['p90_m']:.3f}  mean {r['mean_m']:.3f}  "
            f"<=0.1 {f['0.1']:.1%}  <=0.2 {f['0.2']:.1%}  <=0.5 {f['0.5']:.1%}  "
            f"complete {r.get('completeness', {}).get('fraction', float('nan')):.1%}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_drive_arguments(ap, seeds=[0, 41, 42], preset="kitti_loop")
    ap.add_argument("--export-arg", dest="export_args", action="append", default=[],
                    help="extra `dinovo export` argument (repeat), e.g. --export-arg=--max-range=1.0")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "map_export.json")
    args = ap.parse_args()
    rows: list[dict] = []
    for seed in args.seeds:
        for r in one_seed(seed, args):
            rows.append(r)
            print(line(r), flush=True)
        e = rows[-1]
        print(f"         export keeps {e['kept_of_raw_within_0.2']:.0%} of the raw points within 0.2 m; "
              f"better: {e['better_than_raw']}; targets: {e['meets_targets']}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "frames": args.frames,
                                    "size": args.size, "preset": args.preset, "overrides": args.overrides,
                                    "export_args": args.export_args, "rows": rows}, indent=2, default=str) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
