"""A rendered closed loop followed by its first frames again: a drive that revisits its start mid-sequence.

A `driving_loop` ends where it began, so frame 0 follows the last frame: the revisit is continuous. Used by
the map-process test and the loop-closure benchmark to get a loop correction before the end of a run (on
the loop alone it comes with the last frames). Images are symbolic links to the loop's.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def revisit_sequence(seq: Path, extra: int, root: Path) -> Path:
    """Write ROOT/sequences/00 (KITTI layout, ground truth in ROOT/poses/00.txt) holding the loop in `seq`
    followed by its first `extra` frames; returns the sequence folder (reused when already written)."""
    seq, root = Path(seq), Path(root)
    out = root / "sequences" / "00"
    if (out / "times.txt").is_file():
        return out
    src = sorted((seq / "image_2").glob("*.png"))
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
    (out / "times.txt").write_text("".join(f"{0.1 * k:.6f}\n" for k in range(len(order))))  # last: marks done
    return out
