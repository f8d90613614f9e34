"""`dinovo demo`: the embedded default end to end (synthetic driving loop -> SLAM -> ATE)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .config import load_config
from .pipeline import Pipeline
from .progress import ProgressCallback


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


def run_demo(out: Path, frames: int = 600, seed: int = 0, show_progress: bool | None = None) -> dict[str, Any]:
    seq = render_cached("driving_loop", Path(out) / "worlds", frames, seed)
    cfg = load_config("default", [f"runtime.seed={seed}"])
    result = Pipeline(cfg, seq, Path(out) / "runs", show_progress=show_progress).run()
    m = result.metrics
    summary = {"run_dir": str(result.run_dir), "frames": m.get("frames"), "fps": round(m.get("fps", 0.0), 2),
               "ate_rmse_m": m.get("ate_rmse_m"), "path_length_m": m.get("path_length_m"),
               "ate_percent_of_path": m.get("ate_percent_of_path"),
               "map": str(result.run_dir / "map.ply"), "plot": str(result.run_dir / "trajectory.png")}
    if m.get("ate_rmse_m") is not None:
        print(f"ATE RMSE: {m['ate_rmse_m']:.6f} m (no loop closure; path {m['path_length_m']:.1f} m)")
    return summary
