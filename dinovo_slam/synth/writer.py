"""Writing a synthetic world as a KITTI odometry sequence (the KITTI reader reads it unchanged).

```
OUT_DIR/world.json                      what was rendered (name, seed, frames, intrinsics, path length, loop)
OUT_DIR/poses/00.txt                    12 numbers a line: row-major 3x4 T_wc (world = first camera)
OUT_DIR/sequences/00/calib.txt          P0..P3: the same K [I | 0] (zero baseline)
OUT_DIR/sequences/00/times.txt          one timestamp (s) a line
OUT_DIR/sequences/00/image_2/%06d.png   RGB 8-bit
OUT_DIR/sequences/00/image_0/%06d.png   grey 8-bit, worlds with a grey camera (city; the reader prefers it)
OUT_DIR/sequences/00/depth/%06d.png     uint16, z-depth in metres = value / 256, 0 = no hit / too far
OUT_DIR/exposure.txt                    city: the exposure gain of each frame
```
"""
from __future__ import annotations

import json
import re
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..errors import DatasetError
from .worlds import SynthWorld, build_world

SEQUENCE = "00"
DEPTH_SCALE = 256.0


def depth_to_png16(depth: np.ndarray) -> np.ndarray:
    """Metres -> KITTI uint16 (value = round(256 z)); 0 and anything unrepresentable stay 0."""
    v = np.round(np.asarray(depth, np.float64) * DEPTH_SCALE)
    v[~np.isfinite(v) | (v <= 0) | (v > 65535)] = 0
    return v.astype(np.uint16)


def load_world_frame_depth(path: str | Path) -> np.ndarray:
    """A synthetic depth PNG as float32 metres (0 = invalid)."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"cannot read depth image {path}")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DatasetError(f"{path}: expected a single-channel 16-bit depth PNG, got {raw.dtype} {raw.shape}")
    return raw.astype(np.float32) / np.float32(DEPTH_SCALE)


def _fmt_row(values) -> str:
    return " ".join(f"{float(v):.9e}" for v in values)


def write_layout(world: SynthWorld, out_dir: Path, order: np.ndarray | None = None) -> Path:
    """Everything but the images: calib, times, poses, the world's extra files. `order`: the world frames
    written (a clip), in sequence order; times start at the first one's. Returns the sequence folder."""
    order = np.arange(world.frames) if order is None else np.asarray(order, np.int64)
    seq = out_dir / "sequences" / SEQUENCE
    (seq / "image_2").mkdir(parents=True, exist_ok=True)
    if world.grey_camera:
        (seq / "image_0").mkdir(parents=True, exist_ok=True)
    (seq / "depth").mkdir(parents=True, exist_ok=True)
    (out_dir / "poses").mkdir(parents=True, exist_ok=True)
    K = world.intrinsics.matrix()
    P = np.hstack([K, np.zeros((3, 1))]).ravel()
    (seq / "calib.txt").write_text("".join(f"P{i}: {_fmt_row(P)}\n" for i in range(4)))
    times = world.times[order] - world.times[order[0]]
    (seq / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
    (out_dir / "poses" / f"{SEQUENCE}.txt").write_text(
        "".join(_fmt_row(T[:3, :4].ravel()) + "\n" for T in world.poses_wc[order]))
    for name, text in world.extra_files().items():
        lines = text.splitlines(keepends=True)
        if len(order) != world.frames and len(lines) == world.frames:  # per-frame files follow the clip
            text = "".join(lines[i] for i in order)
        (out_dir / name).write_text(text)
    return seq


def _png_params() -> tuple[list[int], list[int]]:
    """Fast lossless PNG settings: textured images hardly compress, so encoding speed wins (the sub
    filter with Huffman-only coding is twice as fast as deflate level 1, for ~20% larger files)."""
    rgb = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    depth = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):
        rgb += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
                cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]
        depth += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]
    return rgb, depth


def _remove_stale(folder: Path, frames: int) -> None:
    """Frames of an earlier, longer rendering into the same folder (only our own %06d.png names)."""
    for p in folder.glob("*.png"):
        m = re.fullmatch(r"(\d{6})\.png", p.name)
        if m and int(m.group(1)) >= frames:
            p.unlink()


def render_world(world: str, out_dir: Path, frames: int | None = None, seed: int = 0, width: int | None = None,
                 height: int | None = None, progress: Callable[[int, int], None] | None = None,
                 route: str = "auto", clip: tuple[int, int] | None = None) -> Path:
    """Render `world` into `out_dir` in the KITTI odometry layout; returns the sequence folder.

    Deterministic: the same arguments give byte-identical files. Unknown worlds raise ValueError.
    `route` is the city's route mode (auto | drive | tour). `clip` = (first, count): only these frames of
    the `frames`-frame route (e.g. one turn of a long drive), numbered from 0; world.json's `clip` holds
    the route frame of each.
    """
    w = build_world(world, frames, seed, width, height, route=route)
    order = np.arange(w.frames)
    if clip is not None:
        first, count = clip
        if first < 0 or count < 2 or first + count > w.frames:
            raise ValueError(f"clip {first}:{count} does not fit the {w.frames}-frame route (FIRST >= 0, "
                             f"COUNT >= 2, FIRST + COUNT <= frames)")
        order = np.arange(first, first + count)
    out_dir = Path(out_dir)
    seq = write_layout(w, out_dir, order)
    img_dir, grey_dir, depth_dir = seq / "image_2", seq / "image_0", seq / "depth"
    _remove_stale(img_dir, len(order))
    _remove_stale(depth_dir, len(order))
    if grey_dir.is_dir():  # a world without a grey camera over an earlier city: the reader would pick image_0
        _remove_stale(grey_dir, len(order) if w.grey_camera else 0)
        if not w.grey_camera and not any(grey_dir.iterdir()):
            grey_dir.rmdir()
    rgb_params, depth_params = _png_params()

    def write(k: int, rgb: np.ndarray, depth: np.ndarray) -> None:
        name = f"{k:06d}.png"
        if not cv2.imwrite(str(img_dir / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), rgb_params):
            raise DatasetError(f"cannot write {img_dir / name}")
        if w.grey_camera and not cv2.imwrite(str(grey_dir / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY),
                                             rgb_params):
            raise DatasetError(f"cannot write {grey_dir / name}")
        if not cv2.imwrite(str(depth_dir / name), depth_to_png16(depth), depth_params):
            raise DatasetError(f"cannot write {depth_dir / name}")

    _ = w.scene  # built before the loop (textures, triangles)
    pending = []
    with ThreadPoolExecutor(max_workers=1) as pool:  # PNG encoding overlaps the next frame's rendering
        for k, frame in enumerate(order):
            rgb, depth = w.render(int(frame))
            pending.append(pool.submit(write, k, rgb, depth))
            if len(pending) > 4:
                pending.pop(0).result()
            if progress is not None:
                progress(k + 1, len(order))
        for f in pending:
            f.result()
    info = w.describe()
    if clip is not None:
        info["clip"] = {"first": int(order[0]), "count": int(len(order)), "frame_order": order.tolist()}
    (out_dir / "world.json").write_text(json.dumps(info, indent=2) + "\n")
    return seq
