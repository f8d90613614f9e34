"""Loop-closure benchmark: ATE with and without loop closure, the loop module's cost per keyframe, and the
aliasing check (every accepted pair's ground-truth distance).

Each run is `dinovo run` in its own process. Worlds are rendered once with `dinovo synth` into --work and
reused.

    .venv/bin/python benchmarks/loop_closure.py                       # driving_loop 600: kitti vs kitti_loop, aliasing
    .venv/bin/python benchmarks/loop_closure.py --frames 200 --skip-aliasing
    .venv/bin/python benchmarks/loop_closure.py --data runs/demo/worlds/driving_loop-600-s0/sequences/00
    .venv/bin/python benchmarks/loop_closure.py --stall --skip-ablations   # + map inline vs worker process

Prints one line per run and writes benchmarks/results/loop.json. The pass marks of issue 5: ATE(kitti_loop)
<= ATE(kitti) / 3 and <= 0.5 % of the path on driving_loop; no accepted loop on `aliasing` farther apart
than ALIAS_MAX_M in ground truth.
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
DINOVO = [sys.executable, "-m", "dinovo_slam.cli"]
ALIAS_MAX_M = 15.0  # an accepted loop whose frames are farther apart in ground truth is false (the aliasing
#                    world repeats its modules every 28 m)


def render(world: str, frames: int, seed: int, work: Path) -> Path:
    root = work / f"{world}-{frames}-s{seed}"
    seq = root / "sequences" / "00"
    if not (seq / "times.txt").is_file():
        subprocess.run(DINOVO + ["synth", world, str(root), "--frames", str(frames), "--seed", str(seed)], check=True)
    return seq


def gt_poses(seq: Path) -> np.ndarray:
    f = seq.parents[1] / "poses" / f"{seq.name}.txt"
    return np.loadtxt(f).reshape(-1, 3, 4)


REUSE = False  # --reuse: take an existing OUT/latest/metrics.json instead of running again


def run(name: str, seq: Path, preset: str, out: Path, overrides: list[str]) -> dict:
    cmd = DINOVO + ["run", str(seq), "-c", preset, "--out", str(out)] + [a for o in overrides for a in ("--set", o)]
    wall = None
    if not (REUSE and (out / "latest" / "metrics.json").is_file()):
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            return {"name": name, "preset": preset, "status": "failed", "stderr": proc.stderr[-2000:]}
    m = json.loads((out / "latest" / "metrics.json").read_text())
    row = {"name": name, "preset": preset, "frames": m.get("frames"), "keyframes": m.get("keyframes"),
           "ate_rmse_m": m.get("ate_rmse_m"), "path_length_m": m.get("path_length_m"),
           "ate_percent_of_path": m.get("ate_percent_of_path"), "fps": m.get("fps"), "wall_s_process": wall,
           "peak_rss_mb": m.get("peak_rss_mb"), "loop_closures": m.get("loop_closures", []),
           "loop_stats": m.get("loop_stats", {}), "overrides": overrides, "run_dir": str((out / "latest").resolve()),
           "reused": wall is None, "map_worker": m.get("map_worker", {}),
           "frontend_waited_for_map_s": frontend_wait(m)}
    print(f"{name:28s} {preset:11s} frontend waited {row['frontend_waited_for_map_s'] or 0:.1f} s  ATE {row['ate_rmse_m']:.3f} m ({row['ate_percent_of_path']:.3f} % of "
          f"{row['path_length_m']:.1f} m)  fps {row['fps']:.2f}  loops "
          f"{sum(1 for l in row['loop_closures'] if l['source'] == 'classical' and not l.get('removed'))} classical, "
          f"{sum(1 for l in row['loop_closures'] if l['source'] == 'proximity')} proximity", flush=True)
    return row


def frontend_wait(m: dict) -> float | None:
    """Seconds the frontend's thread spent on (or waiting for) the map while frames were coming: with the
    worker process, its measured waits; inline, the backend's updates and the loop module's work, which all
    ran on that thread."""
    mw = m.get("map_worker", {})
    if mw.get("mode") == "process":
        return mw.get("wait_s_total")
    ls, bs = m.get("loop_stats", {}), m.get("backend_stats", {})
    total = bs.get("update_s_total", 0.0)  # batch updates; the re-seed is inside the loop module's keyframe time
    for k in ("keyframe", "observe"):
        total += ls.get(f"{k}_ms_mean", 0.0) * ls.get(f"{k}_calls", 0) / 1e3
    return total


def revisit(seq: Path, extra: int, work: Path) -> Path:
    """The loop followed by its first `extra` frames again (a loop correction before the end)."""
    from dinovo_slam.synth.revisit import revisit_sequence

    return revisit_sequence(seq, extra, work / f"{seq.parents[1].name}-revisit{extra}")


def check_pairs(row: dict, gt: np.ndarray) -> list[dict]:
    out = []
    for l in row.get("loop_closures", []):
        d = float(np.linalg.norm(gt[l["frame_i"], :, 3] - gt[l["frame_j"], :, 3]))
        out.append({**l, "gt_distance_m": round(d, 3), "false": d > ALIAS_MAX_M})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, default=None, help="a rendered driving_loop sequence to reuse")
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "bench")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "loop.json")
    ap.add_argument("--skip-aliasing", action="store_true")
    ap.add_argument("--skip-ablations", action="store_true", help="no 'classical only' / 'proximity only' runs")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--reuse", action="store_true", help="reuse finished runs found under --work")
    ap.add_argument("--stall", action="store_true", help="also: the map inline vs in the worker process, on the "
                                                           "loop and on the loop plus a revisit (--revisit frames)")
    ap.add_argument("--revisit", type=int, default=100)
    args = ap.parse_args()
    global REUSE
    REUSE = args.reuse

    seq = args.data or render("driving_loop", args.frames, args.seed, args.work / "worlds")
    rows = [run("driving_loop", seq, p, args.work / f"loop-{p}", args.overrides) for p in ("kitti", "kitti_loop")]
    if args.stall:  # the same loop with the map on the frontend's thread; and a revisit with a mid-run correction
        rows.append(run("driving_loop inline map", seq, "kitti_loop", args.work / "loop-inline",
                        args.overrides + ["backend.process=false"]))
        rseq = revisit(seq, args.revisit, args.work / "worlds")
        for mode in ("true", "false"):
            rows.append(run(f"revisit{args.revisit} process={mode}", rseq, "kitti_loop",
                            args.work / f"revisit-process-{mode}", args.overrides + [f"backend.process={mode}"]))
            rows[-1]["loop_closures"] = check_pairs(rows[-1], gt_poses(rseq)) if "loop_closures" in rows[-1] else []
    for p in () if args.skip_ablations else ("classical", "proximity"):  # each detector alone
        other = "proximity" if p == "classical" else "classical"
        rows.append(run(f"driving_loop {p} only", seq, "kitti_loop", args.work / f"loop-{p}-only",
                        args.overrides + [f"loop.{other}=false"]))
    base, ours = rows[0], rows[1]
    summary = {}
    if base.get("ate_rmse_m") and ours.get("ate_rmse_m"):
        summary = {"ate_kitti_m": base["ate_rmse_m"], "ate_kitti_loop_m": ours["ate_rmse_m"],
                   "ratio": ours["ate_rmse_m"] / base["ate_rmse_m"],
                   "kitti_loop_percent_of_path": ours["ate_percent_of_path"],
                   "pass_third": ours["ate_rmse_m"] <= base["ate_rmse_m"] / 3,
                   "pass_half_percent": ours["ate_percent_of_path"] <= 0.5}
        print(json.dumps(summary))
    for r in rows:
        if "loop_closures" in r and not r["name"].startswith("revisit"):
            r["loop_closures"] = check_pairs(r, gt_poses(seq))
    if not args.skip_aliasing:
        aseq = render("aliasing", args.frames, args.seed, args.work / "worlds")
        row = run("aliasing", aseq, "kitti_loop", args.work / "loop-aliasing", args.overrides)
        if "loop_closures" in row:
            row["loop_closures"] = check_pairs(row, gt_poses(aseq))
            summary["aliasing_false_loops"] = sum(l["false"] for l in row["loop_closures"])
            summary["aliasing_accepted"] = len(row["loop_closures"])
            print(f"aliasing: {summary['aliasing_accepted']} accepted, {summary['aliasing_false_loops']} false")
        rows.append(row)
    result = {"machine": platform.processor() or platform.machine(), "python": platform.python_version(),
              "note": "loop_stats: *_ms_mean/max per call; keyframe_ms = the loop module's whole cost per "
                      "keyframe (retrieval, verification, correction, proximity), in the map worker process "
                      "unless backend.process=false; frontend_waited_for_map_s: the time the frontend's thread "
                      "spent on or waiting for the map while frames came in (the worker's measured waits, or "
                      "inline: backend updates + loop module)",
              "summary": summary, "runs": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
