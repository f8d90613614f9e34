"""KITTI-scale drive with revisits (issue "KITTI-scale maps"): time and memory against frames, loops against
ground truth, ATE with and without loop closure.

Renders the `city` tour once (cached under WORK/worlds: 4,500 frames at 640x192 by default, ~4 km, four closed
loops, streets driven again both ways), runs `dinovo run -c PRESET` on it (own process: fps end to end),
then reads the run's `timeline.csv` (per frame: track time, wait for the map worker, RSS of the pipeline)
and `map_timeline.csv` (per batch: iSAM2 update, freeze, proximity, loop correction and re-seed times, RSS of
the worker). Figures are given at each `--marks` frame count (cumulative: what a run of that length would
have shown), and per accepted loop the ground truth distance and angle between its two cameras.
Writes WORK/long_run.json (and --json), a PNG of the curves (--plot), and prints a table.

    .venv/bin/python benchmarks/long_run.py                                   # 4500 frames, kitti_loop_long
    .venv/bin/python benchmarks/long_run.py --frames 1500 --no-loop-baseline  # shorter
"""
from __future__ import annotations

import argparse
import csv
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
from dinovo_slam.evaluation import evaluate  # noqa: E402
from dinovo_slam.loop.closer import rotation_angle_deg  # noqa: E402
from dinovo_slam.trajectory import Trajectory, read_kitti  # noqa: E402

TRUE_LOOP_M = 15.0  # a loop is true in ground truth when its cameras are this close ...
TRUE_LOOP_DEG = 45.0  # ... and, for a loop that measured no pose, look this much alike (same-place revisit)
# A loop that measured a relative pose (classical) is judged by its rotation: true when its cameras are within
# TRUE_LOOP_M and its measured rotation is within MEASURE_MAX_DEG of ground truth's relative rotation (an
# intersection seen from two streets shares the view at 45-60 degrees: the angle alone would call such a loop
# false when it measured the right pose). Its translation error is listed, not judged: a Sim(3) between two
# local maps couples it to their scales (tour: median 1.8 m for cameras a median 0.7 m apart).
MEASURE_MAX_DEG = 5.0


def render(frames: int, seed: int, size: str, work: Path) -> Path:
    out = work / "worlds" / f"city_{frames}_{seed}_{size}"
    if not (out / "world.json").is_file():
        cmd = [sys.executable, "-m", "dinovo_slam.cli", "synth", "city", str(out), "--frames", str(frames),
               "--seed", str(seed), "--size", size]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        du = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 2**30
        print(f"rendered city seed {seed} ({frames} frames, {size}) in {time.perf_counter() - t0:.0f} s, "
              f"{du:.2f} GiB", flush=True)
    return out / "sequences" / "00"


def run(seq: Path, preset: str, out: Path, overrides: list[str]) -> Path:
    cmd = [sys.executable, "-m", "dinovo_slam.cli", "run", str(seq), "-c", preset, "--out", str(out)]
    cmd += [a for o in overrides for a in ("--set", o)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"run failed ({preset}):\n{proc.stderr[-3000:]}")
    print(f"{preset} {' '.join(overrides)}: {time.perf_counter() - t0:.0f} s", flush=True)
    return (out / "latest").resolve()


def read_csv(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        return {}
    with open(path) as f:
        rows = list(csv.DictReader(f))
    cols = {k: np.array([float(r[k]) for r in rows]) for k in (rows[0] if rows else {})}
    if "frame" in cols and "newest_keyframe" in cols:  # the map's final flush is logged as frame -1: it
        cols["frame"] = np.where(cols["frame"] < 0, cols["newest_keyframe"], cols["frame"])  # comes last
    return cols


def p99(a: np.ndarray) -> float:
    return float(np.percentile(a, 99)) if a.size else 0.0


def at_marks(frames: dict, batches: dict, marks: list[int]) -> list[dict]:
    """Cumulative figures of the first `mark` frames, and the last segment's fps (is it slowing down?)."""
    out, prev = [], 0
    for mark in marks:
        f = frames["frame"] < mark
        if not f.any():
            continue
        b = batches["frame"] < mark if batches else np.zeros(0, bool)
        seg = f & (frames["frame"] >= prev)
        wall = float(frames["wall_s"][f][-1])
        seg_wall = wall - (float(frames["wall_s"][frames["frame"] < prev][-1]) if prev and (frames["frame"] < prev).any() else 0.0)
        upd = batches["isam_update_max_s"][b] if batches else np.zeros(0)
        row = dict(frames=int(f.sum()), wall_s=round(wall, 1), fps=round(f.sum() / wall, 2),
                   segment_fps=round(seg.sum() / seg_wall, 2) if seg_wall > 0 else None,
                   wait_s=round(float(frames["map_wait_s"][f].sum()), 2),
                   wait_share=round(float(frames["map_wait_s"][f].sum()) / wall, 4),
                   wait_max_s=round(float(frames["map_wait_s"][f].max()), 3),
                   pipeline_rss_mb=round(float(frames["rss_mb"][f].max()), 0))
        if batches:
            corr = batches["correction_s"][b]
            row.update(isam_update_p99_s=round(p99(upd), 3), isam_update_max_s=round(float(upd.max()), 3),
                       proximity_max_s=round(float(batches["proximity_s"][b].max()), 3),
                       correction_max_s=round(float(corr.max()), 3), reseed_max_s=round(float(batches["reseed_s"][b].max()), 3),
                       retire_max_s=round(float(batches["retire_s"][b].max()), 3),
                       worker_rss_mb=round(float(batches["rss_mb"][b].max()), 0),
                       landmarks=int(batches["landmarks"][b][-1]), frozen=int(batches["frozen"][b][-1]),
                       factors=int(batches["factors"][b][-1]))
            row["peak_rss_total_mb"] = row["pipeline_rss_mb"] + row["worker_rss_mb"]
        out.append(row)
        prev = mark
    return out


def judge_loops(loops: list[dict], gt: Trajectory, metres_per_unit: float | None = None) -> list[dict]:
    """Each accepted loop (classical and proximity) against ground truth: camera distance and angle, and for a
    loop that measured a relative pose (`rotation`, `translation` in metrics.json), that pose's error against
    ground truth's (translation in metres by `metres_per_unit`, the run's Sim(3) alignment scale)."""
    out = []
    for l in loops:  # frame ids are the rows of the ground truth (one pose per input frame)
        if l.get("removed"):
            continue
        Ti, Tj = gt.poses[int(l["frame_i"])], gt.poses[int(l["frame_j"])]
        dist = float(np.linalg.norm(Ti[:3, 3] - Tj[:3, 3]))
        ang = rotation_angle_deg(Ti[:3, :3].T @ Tj[:3, :3])
        row = dict(frame_i=int(l["frame_i"]), frame_j=int(l["frame_j"]), source=l.get("source"),
                   gt_distance_m=round(dist, 2), gt_angle_deg=round(ang, 1))
        if "rotation" in l and "translation" in l and metres_per_unit:
            rel = np.linalg.inv(Ti) @ Tj
            rot_err = rotation_angle_deg(np.asarray(l["rotation"], float).T @ rel[:3, :3])
            t_err = float(np.linalg.norm(np.asarray(l["translation"], float) * metres_per_unit - rel[:3, 3]))
            row.update(rotation_error_deg=round(rot_err, 2), translation_error_m=round(t_err, 2))
            row["true"] = bool(dist < TRUE_LOOP_M and rot_err <= MEASURE_MAX_DEG)
        else:
            row["true"] = bool(dist < TRUE_LOOP_M and ang < TRUE_LOOP_DEG)
        out.append(row)
    return out


def plot(frames: dict, batches: dict, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    k = 50
    t = frames["track_s"] + frames["map_wait_s"]
    ax[0].plot(frames["frame"][k - 1:], np.convolve(t, np.ones(k) / k, "valid") * 1e3, label="per-frame time (50-frame mean)")
    ax[0].plot(frames["frame"], frames["map_wait_s"] * 1e3, ".", ms=2, label="wait for the map worker")
    ax[0].set_ylabel("ms")
    ax[0].legend(loc="upper left")
    if batches:
        ax[1].semilogy(batches["frame"], np.maximum(batches["isam_update_max_s"], 1e-4), ".", ms=2, label="iSAM2 update")
        for key, mk in (("retire_s", "v"), ("proximity_s", "^"), ("correction_s", "s")):
            m = batches[key] > 1e-3  # the rows where it ran (a skipped step still times a few microseconds)
            ax[1].semilogy(batches["frame"][m], batches[key][m], mk, ms=4, label=key[:-2])
        ax[1].set_ylabel("s")
        ax[1].legend(loc="upper left", fontsize=8)
        ax[2].plot(batches["frame"], batches["rss_mb"], label="map worker RSS")
    ax[2].plot(frames["frame"], frames["rss_mb"], label="pipeline RSS")
    ax[2].set_ylabel("MiB")
    ax[2].set_xlabel("frame")
    ax[2].legend(loc="upper left")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=4500)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--size", default="640x192")
    ap.add_argument("--preset", default="kitti_loop_long",
                    help="kitti_loop_long: kitti_loop with the bounded map (200 active keyframes) it is measured with")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="KEY=VALUE for dinovo run")
    ap.add_argument("--marks", type=int, nargs="+", default=[1500, 3000, 4500])
    ap.add_argument("--no-loop-baseline", action="store_true", help="skip the run without loop closure")
    ap.add_argument("--baseline-run", type=Path, default=None,
                    help="a finished run folder of the same drive without loop closure, evaluated instead of "
                         "running it again (the baseline does not depend on the loop code)")
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "bench_long")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "long_run.json")
    ap.add_argument("--plot", type=Path, default=ROOT / "benchmarks" / "results" / "long_run.png")
    args = ap.parse_args()

    seq = render(args.frames, args.seed, args.size, args.work)
    gt = read_kitti(seq.parents[1] / "poses" / "00.txt", seq / "times.txt")
    tag = f"city_{args.frames}_{args.seed}"
    rd = run(seq, args.preset, args.work / "runs" / f"{tag}_{args.preset}", args.overrides)
    metrics = json.loads((rd / "metrics.json").read_text())
    frames, batches = read_csv(rd / "timeline.csv"), read_csv(rd / "map_timeline.csv")
    ev = evaluate(read_kitti(rd / "trajectory_kitti.txt", seq / "times.txt"), gt)
    result = dict(machine=f"{platform.node()} ({platform.processor() or platform.machine()})",
                  world=str(seq), frames=args.frames, size=args.size, preset=args.preset, overrides=args.overrides,
                  path_length_m=round(ev.path_length_m, 1), ate_rmse_m=round(ev.ate_rmse_m, 3),
                  ate_percent=round(ev.ate_percent_of_path, 3), fps=round(metrics["fps"], 2),
                  wall_s=round(metrics["wall_s"], 1), marks=at_marks(frames, batches, args.marks),
                  loops=judge_loops(metrics.get("loop_closures", []), gt, metrics.get("sim3_scale")),
                  map_accuracy=metrics.get("map_accuracy"), run_dir=str(rd))
    result["false_loops"] = sum(not l["true"] for l in result["loops"])
    if not args.no_loop_baseline:
        rb = args.baseline_run.resolve() if args.baseline_run else run(
            seq, args.preset, args.work / "runs" / f"{tag}_{args.preset}_noloop",
            args.overrides + ["loop.proximity=false", "loop.classical=false"])
        mb = json.loads((rb / "metrics.json").read_text())
        if mb.get("status") != "ok" or mb.get("frames") != args.frames:
            raise SystemExit(f"baseline run {rb}: status {mb.get('status')}, {mb.get('frames')} frames "
                             f"(needs a finished run of {args.frames} frames)")
        eb = evaluate(read_kitti(rb / "trajectory_kitti.txt", seq / "times.txt"), gt)
        result["no_loop"] = dict(ate_rmse_m=round(eb.ate_rmse_m, 3), ate_percent=round(eb.ate_percent_of_path, 3),
                                 fps=round(mb["fps"], 2), run_dir=str(rb))
        result["loop_over_no_loop"] = round(ev.ate_rmse_m / max(eb.ate_rmse_m, 1e-9), 3)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    plot(frames, batches, args.plot, f"{tag} {args.preset} {' '.join(args.overrides)}")
    print(f"ATE {result['ate_rmse_m']} m ({result['ate_percent']} % of {result['path_length_m']} m), "
          f"{result['fps']} fps; loops {len(result['loops'])} ({result['false_loops']} false)"
          + (f"; without loops {result['no_loop']['ate_rmse_m']} m (ratio {result['loop_over_no_loop']})"
             if "no_loop" in result else ""))
    keys = ["frames", "fps", "segment_fps", "wait_share", "wait_max_s", "isam_update_p99_s", "isam_update_max_s",
            "proximity_max_s", "correction_max_s", "retire_max_s", "pipeline_rss_mb", "worker_rss_mb"]
    print(" | ".join(keys))
    for m in result["marks"]:
        print(" | ".join(str(m.get(k)) for k in keys))
    print(f"wrote {args.json} and {args.plot}")


if __name__ == "__main__":
    main()
