"""A rendered closed loop followed by its first frames again: a drive that revisits its start mid-sequence.

A `driving_loop` ends where it began, so frame 0 follows the last frame: the revisit is continuous. Used by
the map-process test and the loop-closure benchmark to get a loop correction before the end of a run (on
the loop alone it comes with the last frames). Images are symbolic links to the loop's. ROOT/world.json is the
loop's world.json with a `revisit` entry (`frame_order`: the loop frame each frame shows), so that tools
that rebuild the world (`dinovo eval-map`) find it.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def revisit_sequence(seq: Path, extra: int, root: Path) -> Path:
    """Write ROOT/sequences/00 (KITTI layout, ground truth in ROOT/poses/00.txt) holding the loop in `seq`
    followed by its first `extra` frames; returns the sequence folder (reused when already written)."""
    seq, root = Path(seq), Path(root)
    out = root / "sequences" / "00"
    src = sorted((seq / "image_2").glob("*.png"))
    if (out / "times.txt").is_file():
        if not (root / "world.json").is_file() and src:  # written before revisits had a world.json
            n = len((out / "times.txt").read_text().split())
            _write_world_info(seq, root, list(range(len(src))) + list(range(max(0, n - len(src)))))
        return out
    if not src or not 0 < extra <= len(src):
        raise ValueError(f"revisit_sequence: {seq} has {len(src)} frames; cannot revisit {extra}")
    order = list(range(len(src))) + list(range(extra))
    (out / "image_2").mkdir(parents=True, exist_ok=True)
    for k, i in enumerate(order):
        dst = out / "image_2" / f"{k:06d}.png"
        if not dst.is_symlink():
            dst.symlink_to(src[i].resolve())
    (out / "calib.txt").write_text((seq / "calib.txt").read_text())
    gt = np.loadtxt(seq.parents[1] / "poses" / f"{seq.name}.txt").reshape(-1, 12)
    (root / "poses").mkdir(parents=True, exist_ok=True)
    np.savetxt(root / "poses" / "00.txt", gt[order])
    _write_world_info(seq, root, order)
    (out / "times.txt").write_text("".join(f"{0.1 * k:.6f}\n" for k in range(len(order))))  # last: marks done
    return out


def _write_world_info(seq: Path, root: Path, order: list[int]) -> None:
    """ROOT/world.json: the loop's world.json (which rebuilds the world) plus the revisit's frame order."""
    src = seq.parents[1] / "world.json"
    if not src.is_file():
        return
    info = json.loads(src.read_text())
    info["revisit"] = {"sequence_frames": len(order), "frame_order": [int(i) for i in order]}
    (root / "world.json").write_text(json.dumps(info, indent=2) + "\n")
