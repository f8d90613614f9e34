"""Lucas-Kanade track accuracy against ground-truth correspondences, per window size and depth (issue
"Globally consistent maps": the classical frontend's scale drift).

On a rendered `driving_loop` world (cached like benchmarks/map_export.py), every STRIDE-th frame: the
frontend's patches (its structure prior and adaptive selector), their true positions 1..K frames later (the
world's depth and poses; points occluded in the later frame dropped), and LK tracks the way the frontend makes
them: chained frame to frame from the previous track, started at the truth plus 0.5 px of noise (the
reprojection guess of a converged window). Per window size it reports the end-point error and the error
along the true flow (negative: the flow was measured too short), by true depth. A window much larger than
the patch's neighbourhood averages a motion that varies inside it (the road under the camera expands and
shears): the near points' flow comes out short, which the window BA turns into scale drift.
Prints a table and writes benchmarks/results/lk_accuracy.json.

    .venv/bin/python benchmarks/lk_accuracy.py --windows 7 9 11 15 21 --seeds 42
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from map_export import render  # noqa: E402

from dinovo_slam.synth.writer import load_world_frame_depth  # noqa: E402
from dinovo_slam.trajectory import read_kitti  # noqa: E402
from frontend.geometry_np import project_patches  # noqa: E402
from frontend.lk import LKParams, PyramidCache, track_points  # noqa: E402
from frontend.selector import select_patches  # noqa: E402
from frontend.structure import structure_prior  # noqa: E402

DEPTH_BINS = ((0.0, 10.0), (10.0, 20.0), (20.0, 40.0), (40.0, np.inf))  # metres
GUESS_NOISE_PX = 0.5
VISIBLE_TOL = (0.02, 0.05)  # relative, absolute (m): the later frame's depth there must match the point's


class World:
    """Images, depth maps (metres), poses T_cw and intrinsics of a rendered world."""

    def __init__(self, folder: Path) -> None:
        meta = json.loads((folder / "world.json").read_text())
        self.K = np.array([meta["intrinsics"][k] for k in ("fx", "fy", "cx", "cy")])
        self.size = (int(meta["width"]), int(meta["height"]))
        seq = next((folder / "sequences").iterdir())
        self.T_cw = np.linalg.inv(read_kitti(folder / "poses" / f"{seq.name}.txt", seq / "times.txt").poses)
        self.images = sorted((seq / "image_2").iterdir())
        self.depths = sorted((seq / "depth").iterdir())

    def gray(self, i: int) -> np.ndarray:
        return cv2.imread(str(self.images[i]), cv2.IMREAD_GRAYSCALE)

    def depth(self, i: int) -> np.ndarray:
        return load_world_frame_depth(self.depths[i])

    def project(self, i: int, j: int, xy: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels of frame i at depth z (> 0), seen from frame j: (pixels, depth in j)."""
        return project_patches(self.T_cw[i], self.T_cw[j], xy, 1.0 / np.maximum(z, 1e-9), self.K)


def sample(depth: np.ndarray, xy: np.ndarray) -> np.ndarray:
    xi = np.clip(np.round(xy).astype(int), 0, [depth.shape[1] - 1, depth.shape[0] - 1])
    return depth[xi[:, 1], xi[:, 0]]


def measure(world: World, window: int, steps: int, stride: int, patches: int, seed: int) -> list[dict]:
    """Per (frame, k) the chained tracks' errors: end point, along the true flow, and true depth."""
    rng = np.random.default_rng(seed)
    cache = PyramidCache(LKParams(window=window))
    out = []
    border = 21 // 2 + 2  # the same patches for every window (the frontend's border at its old default)
    for t in range(0, len(world.images) - steps, stride):
        g0 = world.gray(t)
        prior = torch.from_numpy(structure_prior(g0, stride=4, border=border))
        xy0 = select_patches(prior, patches, 8, mode="adaptive", stride=4).numpy().astype(np.float64)
        z0 = sample(world.depth(t), xy0)
        cache.add(t, g0)
        current, alive = xy0.copy(), np.ones(len(xy0), bool)
        for k in range(1, steps + 1):
            cache.add(t + k, world.gray(t + k))
            true, zk = world.project(t, t + k, xy0, z0)
            inside = (true >= 0).all(axis=1) & (true[:, 0] <= world.size[0] - 1) & (true[:, 1] <= world.size[1] - 1)
            later = sample(world.depth(t + k), np.clip(true, 0, [world.size[0] - 1, world.size[1] - 1]))
            visible = inside & (z0 > 0) & (zk > 0) & (np.abs(later - zk) < VISIBLE_TOL[0] * zk + VISIBLE_TOL[1])
            guess = true + rng.normal(0.0, GUESS_NOISE_PX, true.shape)
            res = track_points(cache, t + k - 1, t + k, current, guess, world.size)
            alive &= res.ok
            current = res.xy
            flow = true - xy0
            m = alive & visible & (np.linalg.norm(flow, axis=1) > 0.5)
            err = current[m] - true[m]
            unit = flow[m] / np.linalg.norm(flow[m], axis=1, keepdims=True)
            out.append({"k": k, "end_point": np.linalg.norm(err, axis=1), "along": (err * unit).sum(axis=1),
                        "depth": z0[m]})
        cache.keep_only(set())
    return out


def summarise(rows: list[dict], steps: int) -> list[dict]:
    table = []
    for k in range(1, steps + 1):
        sel = [r for r in rows if r["k"] == k]
        ep = np.concatenate([r["end_point"] for r in sel])
        al = np.concatenate([r["along"] for r in sel])
        z = np.concatenate([r["depth"] for r in sel])
        entry = {"k": k, "tracks": int(ep.size), "end_point_median_px": float(np.median(ep)),
                 "end_point_p90_px": float(np.percentile(ep, 90)), "along_flow_median_px": float(np.median(al)),
                 "by_depth": []}
        for lo, hi in DEPTH_BINS:
            m = (z >= lo) & (z < hi)
            if m.sum() >= 20:
                entry["by_depth"].append({"depth_m": [lo, None if np.isinf(hi) else hi], "tracks": int(m.sum()),
                                          "end_point_median_px": float(np.median(ep[m])),
                                          "along_flow_median_px": float(np.median(al[m]))})
        table.append(entry)
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[42])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--size", default="640x192")
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "bench_map")
    ap.add_argument("--windows", type=int, nargs="+", default=[7, 9, 11, 15, 21])
    ap.add_argument("--steps", type=int, default=2, help="chained frames per track")
    ap.add_argument("--stride", type=int, default=7, help="every STRIDE-th frame starts new tracks")
    ap.add_argument("--patches", type=int, default=100)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "lk_accuracy.json")
    args = ap.parse_args()
    results = []
    for seed in args.seeds:
        world = World(render(seed, args.frames, args.size, args.work))
        for window in args.windows:
            table = summarise(measure(world, window, args.steps, args.stride, args.patches, seed), args.steps)
            results.append({"seed": seed, "window": window, "by_step": table})
            for e in table:
                near = e["by_depth"][0] if e["by_depth"] and e["by_depth"][0]["depth_m"][0] == 0.0 else None
                near_txt = (f"  near (<10 m) {near['end_point_median_px']:.3f} px, along flow "
                            f"{near['along_flow_median_px']:+.3f}" if near else "")
                print(f"seed {seed:3d} window {window:2d} k={e['k']}: {e['tracks']} tracks, end point median "
                      f"{e['end_point_median_px']:.3f} p90 {e['end_point_p90_px']:.3f} px{near_txt}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "size": args.size,
                                    "guess_noise_px": GUESS_NOISE_PX, "steps": args.steps, "stride": args.stride,
                                    "results": results}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
