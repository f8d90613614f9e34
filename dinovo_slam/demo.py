"""`dinovo demo`: the embedded default end to end.

Renders the synthetic driving loop once (cached under OUT/worlds), runs it without loop closure (the
`kitti` preset, the paper's "Ours") and with it (`kitti_loop`, "Ours*"), and prints both ATEs, where
each run folder's map.ply and trajectory.png are, and the path of OUT/demo_summary.json (every figure of both
runs, as JSON).
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from .config import load_config
from .pipeline import Pipeline
from .progress import ProgressCallback
from .run_folder import write_json

log = logging.getLogger("dinovo_slam.demo")

DEMO_WORLD = "driving_loop"
DEMO_RUNS = (("without loop closure", "kitti"), ("with loop closure", "kitti_loop"))


def render_cached(world: str, root: Path, frames: int, seed: int) -> Path:
    """Render `world` under root/<world>-<frames>-<seed> unless an identical rendering is already there."""
    from .synth import render_world

    out = root / f"{world}-{frames}-s{seed}"
    seq = out / "sequences" / "00"
    info = out / "world.json"
    if info.is_file() and (seq / "times.txt").is_file():
        meta = json.loads(info.read_text())
        if meta.get("frames") == frames and meta.get("seed") == seed:
            return seq
    bar = ProgressCallback(f"rendering {world}")
    try:
        return render_world(world, out, frames=frames, seed=seed, progress=bar)
    finally:
        bar.close()


def _run_one(label: str, preset: str, seq: Path, out: Path, seed: int, overrides: list[str],
             show_progress: bool | None) -> dict[str, Any]:
    cfg = load_config(preset, [f"runtime.seed={seed}", *overrides])
    try:
        result = Pipeline(cfg, seq, out / preset, show_progress=show_progress).run()
    except Exception as exc:  # noqa: BLE001 - the other run's result is still worth showing
        log.error("demo run %s (%s) failed: %s", label, preset, exc)
        return {"label": label, "preset": preset, "status": "failed", "error": str(exc), "ate_rmse_m": None}
    m = result.metrics
    return {"label": label, "preset": preset, "status": result.status, "run_dir": str(result.run_dir),
            "frames": m.get("frames"), "fps": round(m.get("fps", 0.0), 2), "ate_rmse_m": m.get("ate_rmse_m"),
            "path_length_m": m.get("path_length_m"), "ate_percent_of_path": m.get("ate_percent_of_path"),
            "loop_closures": m.get("loop_closures"),
            "map": str(result.run_dir / "map.ply") if (result.run_dir / "map.ply").is_file() else None,
            "plot": str(result.run_dir / "trajectory.png") if (result.run_dir / "trajectory.png").is_file()
            else None}


SUMMARY_FILE = "demo_summary.json"


def run_demo(out: Path, frames: int = 600, seed: int = 0, show_progress: bool | None = None,
             overrides: list[str] | None = None, printer=print) -> dict[str, Any]:
    """Render (cached), run both presets, print the comparison and where each run's files are; write the
    whole summary to OUT/demo_summary.json (the printout names it) and return it."""
    out = Path(out)
    seq = render_cached(DEMO_WORLD, out / "worlds", frames, seed)
    runs = [_run_one(label, preset, seq, out / "runs", seed, list(overrides or []), show_progress)
            for label, preset in DEMO_RUNS]
    for r in runs:
        ate = r.get("ate_rmse_m")
        head = f"ATE RMSE {r['label']} ({r['preset']}): "
        if ate is None:
            printer(head + f"x ({r.get('error') or 'no Sim(3) ATE'})")
        else:
            printer(head + f"{ate:.3f} m over {r['path_length_m']:.1f} m of path ({r['ate_percent_of_path']:.2f}%)")
        if r.get("run_dir"):
            printer(f"  run folder {r['run_dir']}")
            printer(f"    map:  {r.get('map') or '(not written)'}")
            printer(f"    plot: {r.get('plot') or '(not written)'}")
    base, loop = (r.get("ate_rmse_m") for r in runs)
    if base is not None and loop is not None and base > 0:
        printer(f"loop closure changes the ATE by {100.0 * (loop - base) / base:+.1f}%")
    summary_path = out / SUMMARY_FILE
    summary = {"sequence": str(seq), "frames": frames, "seed": seed, "summary_json": str(summary_path),
               "runs": runs}
    write_json(summary_path, summary)
    printer(f"summary of both runs (JSON): {summary_path}")
    return summary
