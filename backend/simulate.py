"""A synthetic frontend hand-over: known poses and points, the FactorBatches a DPVO-style frontend would emit.

Used by the backend's tests and benchmark (and handy for pipeline tests): no images, only geometry.
Two emission patterns:
- "by_host" (what the frontend does): when a frame's patches leave the window, all their edges (to the next
  `lifetime - 1` frames) arrive in one batch together with the patches themselves;
- "incremental" (the costly pattern, for comparison): every new frame brings one observation of each
  landmark of the last `lifetime` frames, i.e. factors on landmarks already in the graph.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dinovo_slam.types import FactorBatch, Intrinsics


@dataclass
class SyntheticHandover:
    intrinsics: Intrinsics
    width: int
    height: int
    frame_ids: list[int]
    poses_wc: dict[int, np.ndarray]  # ground truth
    guesses_wc: dict[int, np.ndarray]  # what the "frontend" believes (perturbed)
    points_w: dict[int, np.ndarray]  # ground truth, per patch id
    batches: list[FactorBatch]

    @property
    def num_edges(self) -> int:
        return sum(b.num_edges for b in self.batches)


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def trajectory(n: int, step: float = 0.3) -> list[np.ndarray]:
    """A camera moving forward (+z) with gentle lateral sway and small rotations; T_wc per frame."""
    out = []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = _rot(0.02 * np.sin(i / 6.0), 0.05 * np.sin(i / 9.0), 0.01 * np.cos(i / 5.0))
        T[:3, 3] = [0.4 * np.sin(i / 10.0), 0.05 * np.cos(i / 7.0), step * i]
        out.append(T)
    return out


def perturb(T: np.ndarray, rng: np.random.Generator, rot_sigma: float, trans_sigma: float) -> np.ndarray:
    out = T.copy()
    out[:3, :3] = _rot(*rng.normal(0.0, rot_sigma, 3)) @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + rng.normal(0.0, trans_sigma, 3)
    return out


def step_error(poses: dict[int, np.ndarray], truth: dict[int, np.ndarray]) -> float:
    """RMS translation error of the frame-to-frame motions of `poses` against `truth` (the guesses' noise is
    per frame, not a drift: local motion is what the map must get right)."""
    ids = sorted(set(poses) & set(truth))
    rel = lambda P, a, b: np.linalg.inv(P[a]) @ P[b]  # noqa: E731
    errs = [rel(poses, a, b)[:3, 3] - rel(truth, a, b)[:3, 3] for a, b in zip(ids, ids[1:])]
    return float(np.sqrt(np.mean(np.sum(np.square(errs), axis=1))))


def simulate_handover(num_frames: int = 10, patches_per_frame: int = 20, lifetime: int = 6, *,
                      pattern: str = "by_host", pixel_noise: float = 0.0, guess_rot_sigma: float = 0.01,
                      guess_trans_sigma: float = 0.02, exact_first: int = 2, inv_depth_noise: float = 0.1,
                      weight_range: tuple[float, float] = (1.0, 1.0), depth_range: tuple[float, float] = (4.0, 20.0),
                      step: float = 0.3, first_id: int = 0, id_stride: int = 1, seed: int = 0,
                      intrinsics: Intrinsics | None = None, width: int = 640, height: int = 480) -> SyntheticHandover:
    """Frames `first_id + id_stride * i`; each hosts `patches_per_frame` patches observed in the next
    `lifetime - 1` frames (while they project inside the image). Guesses are perturbed except the first
    `exact_first` frames (those fix gauge and scale, so the backend's answer is the ground truth itself)."""
    if pattern not in ("by_host", "incremental"):
        raise ValueError(f"pattern must be by_host | incremental, got {pattern!r}")
    rng = np.random.default_rng(seed)
    K = intrinsics or Intrinsics(500.0, 500.0, (width - 1) / 2.0, (height - 1) / 2.0)
    ids = [first_id + id_stride * i for i in range(num_frames)]
    truth = dict(zip(ids, trajectory(num_frames, step)))
    guesses = {f: (truth[f].copy() if i < exact_first else perturb(truth[f], rng, guess_rot_sigma, guess_trans_sigma))
               for i, f in enumerate(ids)}

    # patches: (pid, host index, pixel, inv depth guess, rgb), observations per patch: list of (target idx, xy)
    points: dict[int, np.ndarray] = {}
    patches = []
    obs: dict[int, list[tuple[int, np.ndarray]]] = {}
    pid = 0
    for hi, h in enumerate(ids):
        T = truth[h]
        for _ in range(patches_per_frame):
            xy = np.array([rng.uniform(10, width - 10), rng.uniform(10, height - 10)])
            d = rng.uniform(*depth_range)
            p_c = np.array([(xy[0] - K.cx) / K.fx * d, (xy[1] - K.cy) / K.fy * d, d])
            points[pid] = T[:3, :3] @ p_c + T[:3, 3]
            inv = (1.0 / d) * float(np.exp(rng.normal(0.0, inv_depth_noise))) if inv_depth_noise else 1.0 / d
            patches.append((pid, hi, xy, inv, rng.integers(0, 256, 3).astype(np.uint8)))
            lst = []
            for ti in range(hi + 1, min(hi + lifetime, num_frames)):
                Tt = truth[ids[ti]]
                q = Tt[:3, :3].T @ (points[pid] - Tt[:3, 3])
                if q[2] <= 0.1:
                    continue
                uv = np.array([K.fx * q[0] / q[2] + K.cx, K.fy * q[1] / q[2] + K.cy])
                if not (0 <= uv[0] < width and 0 <= uv[1] < height):
                    continue
                lst.append((ti, uv + rng.normal(0.0, pixel_noise, 2) if pixel_noise else uv))
            obs[pid] = lst
            pid += 1

    def make(edge_list, new_list, frames) -> FactorBatch:
        E = len(edge_list)
        w = rng.uniform(*weight_range, size=(E, 2)) if weight_range != (1.0, 1.0) else np.ones((E, 2))
        return FactorBatch(
            host=np.array([ids[patches[p][1]] for p, _, _ in edge_list], np.int64).reshape(-1),
            patch_ids=np.array([p for p, _, _ in edge_list], np.int64).reshape(-1),
            target_frame=np.array([ids[t] for _, t, _ in edge_list], np.int64).reshape(-1),
            target_xy=np.array([uv for _, _, uv in edge_list], np.float64).reshape(-1, 2),
            weight=w,
            new_patch_ids=np.array([p for p in new_list], np.int64).reshape(-1),
            new_patch_host=np.array([ids[patches[p][1]] for p in new_list], np.int64).reshape(-1),
            new_patch_xy=np.array([patches[p][2] for p in new_list], np.float64).reshape(-1, 2),
            new_patch_inv_depth=np.array([patches[p][3] for p in new_list], np.float64).reshape(-1),
            new_patch_rgb=np.array([patches[p][4] for p in new_list], np.uint8).reshape(-1, 3),
            pose_guesses_wc={ids[i]: guesses[ids[i]].copy() for i in sorted(frames)},
        )

    by_host: dict[int, list[int]] = {}
    for p, hi, *_ in patches:
        by_host.setdefault(hi, []).append(p)
    batches = []
    if pattern == "by_host":
        for hi in range(num_frames):
            edges = [(p, t, uv) for p in by_host.get(hi, []) for t, uv in obs[p]]
            frames = {hi} | {t for _, t, _ in edges}
            batches.append(make(edges, by_host.get(hi, []), frames))
    else:
        # frame t brings: the patches of frame t-2 with their observations in t-1 and t, and one
        # observation in t of every older landmark that is still within its lifetime
        for t in range(2, num_frames):
            new = by_host.get(t - 2, [])
            edges = [(p, ti, uv) for p in new for ti, uv in obs[p] if ti <= t]
            for hi in range(max(0, t - lifetime + 1), t - 2):
                edges += [(p, ti, uv) for p in by_host.get(hi, []) for ti, uv in obs[p] if ti == t]
            frames = {t - 2} | {ti for _, ti, _ in edges} | {patches[p][1] for p, _, _ in edges}
            batches.append(make(edges, new, frames))
    return SyntheticHandover(K, width, height, ids, truth, guesses, points, batches)
