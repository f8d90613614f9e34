"""The `city` world: a street grid driven like KITTI, with turns, traffic and exposure changes.

Blocks of 60-140 m between 12 m streets, lined with the street worlds' textured buildings (gaps between
them, open corners with rounded kerbs so that a turn shows the new street), poles, trees and parked cars;
asphalt, lane markings and crossings; a distant skyline. The camera is KITTI's (1241 x 376, 00-02
calibration, 10 Hz) on a car driving the right-hand lane (city_route.py). Cars drive along other lanes,
each once (from rest, then braking to a stop), timed to pass while the camera is near; they are ray cast
per frame and composed with the static scene by depth, so they appear in the depth images too. Each
frame's exposure gain (a smooth random walk with sudden steps) scales its colours.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ..types import Intrinsics
from .city_route import (LANE_OFFSET_M, MODES, START_BEFORE_NODE_M, STREET_HALF_M, TOUR_MIN_FRAMES,
                         TOUR_SPEED_MPS, SPEED_MPS, Grid, LanePath, Node, Revisit, arc_time, draw_turn_radius,
                         drive_nodes, find_revisits, frame_poses, lane_path, loops_closed, make_grid,
                         speed_profile, tour_nodes, tour_ok, vibration, weave)
from .scene import MAX_DEPTH_M, Material, SceneBuilder
from .textures import TextureBank, standard_bank
from .worlds import SynthWorld, _car, _facade_materials, _furniture, _roof, _row, _rng, _Street

SIDEWALK_M = 3.0  # kerb to building fronts
KERB_RADIUS_M = (6.0, 12.0)  # rounded block corners (more where the car turns right round them)
CAR_SIZE_M = (4.2, 1.8, 1.55)
CAR_TRIANGLES = 20  # two boxes of five quads
CAR_ACCEL, CAR_DECEL = 2.0, 3.0
CAR_CLEARANCE_M = 4.0  # from the camera's path, everywhere
NODE_CLEAR_M = STREET_HALF_M + CAR_SIZE_M[0] / 2 + 3.0  # moving cars stop this far from an intersection
GAIN_RANGE = (0.8, 1.25)
GAIN_STEP = 1.1  # sudden exposure steps: x or / 1.1
GAIN_STEP_EVERY = 150.0  # frames, on average


# ------------------------------------------------------------------------------------------------ plan

@dataclass(frozen=True)
class Vehicle:
    """A car waiting at `start` (map, footprint centre) that drives off along `direction` at `depart_s`,
    cruises at up to `speed_mps` and brakes to a stop `distance_m` further on."""

    start: tuple[float, float]
    direction: tuple[float, float]
    depart_s: float
    distance_m: float
    speed_mps: float

    def travelled(self, t: float) -> float:
        return _trapezoid(t - self.depart_s, self.distance_m, self.speed_mps, CAR_ACCEL, CAR_DECEL)

    def to_json(self) -> dict:
        return {"start_xy_m": list(self.start), "direction_xy": list(self.direction), "depart_s": self.depart_s,
                "distance_m": self.distance_m, "speed_mps": self.speed_mps}

    @staticmethod
    def from_json(d: dict) -> "Vehicle":
        return Vehicle(tuple(d["start_xy_m"]), tuple(d["direction_xy"]), d["depart_s"], d["distance_m"],
                       d["speed_mps"])


def _trapezoid(tau: float, length: float, v: float, acc: float, dec: float) -> float:
    """Distance after `tau` s of a drive from rest to rest over `length` m (cruise speed at most v)."""
    if tau <= 0.0:
        return 0.0
    v = min(v, float(np.sqrt(2.0 * length * acc * dec / (acc + dec))))
    t1, t3 = v / acc, v / dec
    d1, d3 = v * t1 / 2, v * t3 / 2
    t2 = (length - d1 - d3) / v
    if tau < t1:
        return 0.5 * acc * tau * tau
    if tau < t1 + t2:
        return d1 + v * (tau - t1)
    u = tau - t1 - t2
    return length if u >= t3 else d1 + v * t2 + v * u - 0.5 * dec * u * u


@dataclass
class CityPlan:
    mode: str
    grid: Grid
    nodes: list[Node]  # intersections of the route up to the one after the last frame (node 0: behind)
    node_frames: list[int]  # frame passing each node (-1: node 0)
    path: LanePath  # the driven lane up to the last frame
    s_k: np.ndarray  # per frame: arc length (m), time (s), speed (m/s)
    t_k: np.ndarray
    speed_k: np.ndarray
    poses_mc: np.ndarray
    turns: list[dict]
    revisits: list[Revisit]
    extent: tuple[int, int, int, int]  # grid lines built: i0, i1, j0, j1
    right_turns: dict[tuple[int, int, int, int], float] = field(default_factory=dict)  # corner -> radius
    vehicles: list[Vehicle] = field(default_factory=list)
    gains: np.ndarray = field(default_factory=lambda: np.ones(0))
    gain_steps: list[int] = field(default_factory=list)


def route_mode(route: str, frames: int) -> str:
    if route == "auto":
        return "tour" if frames >= TOUR_MIN_FRAMES else "drive"
    if route not in MODES:
        raise ValueError(f"unknown city route mode {route!r}; choose one of: auto, {', '.join(MODES)}")
    return route


def plan_city(frames: int, seed: int, route: str = "auto", fps: float = 10.0) -> CityPlan:
    """The route, poses, traffic and exposure of a city world. A tour that misses its revisit promise
    (tour_ok) is drawn again from the next streams, a few times."""
    mode = route_mode(route, frames)
    for attempt in range(8 if mode == "tour" else 1):
        plan = _plan_route(frames, seed, mode, fps, attempt)
        if mode == "drive" or tour_ok(plan.revisits):
            break
    plan.vehicles = _plan_traffic(plan, _rng(seed, "city", 8))
    plan.gains, plan.gain_steps = exposure_gains(_rng(seed, "city", 9), frames)
    return plan


def _plan_route(frames: int, seed: int, mode: str, fps: float, attempt: int) -> CityPlan:
    def rng(stream: int) -> np.random.Generator:
        return _rng(seed, "city", stream + 100 * attempt)

    duration = max(frames - 1, 1) / fps
    budget = duration * SPEED_MPS[1] + 2 * START_BEFORE_NODE_M + 50.0  # enough road at top speed
    grid = make_grid(rng(1), int(budget / (2 * STREET_HALF_M + 60.0)) + 4)
    if mode == "drive":
        nodes = drive_nodes(rng(2), grid, budget)
    else:
        nodes = tour_nodes(rng(2), grid, budget, duration * TOUR_SPEED_MPS)
    r_rng = rng(3)
    radii = {k: draw_turn_radius(r_rng) for k in range(1, len(nodes) - 1)}
    path = weave(lane_path(grid, nodes, radii), rng(4))
    speed = speed_profile(path, rng(5))
    t = arc_time(path, speed)
    t_k = np.arange(frames) / fps
    s_k = np.interp(t_k, t, path.s)
    poses = frame_poses(path, s_k, vibration(rng(6), t_k))
    return _finish_plan(mode, grid, nodes, path, s_k, t_k, np.interp(s_k, path.s, speed), poses)


def _finish_plan(mode: str, grid: Grid, nodes: list[Node], path: LanePath, s_k: np.ndarray, t_k: np.ndarray,
                 speed_k: np.ndarray, poses: np.ndarray) -> CityPlan:
    """Cut the route at the last frame; frame ranges of the turns; revisits; the grid lines to build."""
    s_end = float(s_k[-1])
    turns, right = [], {}
    for tr in path.turns:
        if tr.s0 >= s_end:
            break
        k0 = int(np.searchsorted(s_k, tr.s0))
        k1 = max(int(np.searchsorted(s_k, tr.s1, side="right")) - 1, k0)
        n = nodes[tr.node_index]
        turns.append({"node": list(n), "frames": [k0, k1], "angle_deg": 90.0 if tr.left else -90.0,
                      "radius_m": round(tr.radius, 3), "direction": "left" if tr.left else "right"})
        if not tr.left:  # the block corner inside a right turn needs a rounder kerb
            e_in = np.subtract(n, nodes[tr.node_index - 1])
            e_out = np.subtract(nodes[tr.node_index + 1], n)
            key = (n[0], n[1], int(e_out[0] - e_in[0]), int(e_out[1] - e_in[1]))
            right[key] = max(right.get(key, 0.0), tr.radius)
    keep = int(np.searchsorted(path.node_s[1:], s_end)) + 2  # node 0, the nodes passed, the next one
    nodes = nodes[:min(keep, len(nodes))]
    node_frames = [-1] + [int(np.argmin(np.abs(s_k - s))) if s <= s_end else -1 for s in path.node_s[1:len(nodes)]]
    n_path = int(s_end / (path.s[1] - path.s[0])) + 2
    cut = LanePath(path.xy[:n_path], path.heading[:n_path], path.curvature[:n_path], path.node_s, path.turns)
    yaw = np.interp(s_k, path.s, path.heading)
    revisits = find_revisits(poses[:, :2, 3], yaw)
    ij = np.array(nodes)
    extent = (int(ij[:, 0].min()) - 1, int(ij[:, 0].max()) + 1, int(ij[:, 1].min()) - 1, int(ij[:, 1].max()) + 1)
    return CityPlan(mode, grid, nodes, node_frames, cut, s_k, t_k, speed_k, poses, turns, revisits, extent, right)


def exposure_gains(rng: np.random.Generator, frames: int) -> tuple[np.ndarray, list[int]]:
    """Per-frame gain: a smooth random walk (log-normal, about 6%, reverting over ~50 frames) plus
    sudden steps of 10% about every GAIN_STEP_EVERY frames, always within GAIN_RANGE."""
    lo, hi = np.log(GAIN_RANGE[0]), np.log(GAIN_RANGE[1])
    noise = rng.standard_normal(frames)
    steps_at = rng.random(frames) < 1.0 / GAIN_STEP_EVERY
    signs = rng.choice([-1.0, 1.0], frames)
    walk, level = 0.0, 0.0
    out = np.empty(frames)
    steps: list[int] = []
    for k in range(frames):
        walk = 0.98 * walk + 0.012 * noise[k]
        if steps_at[k] and k > 0:
            sign = -np.sign(level) if abs(level) > 0.08 else signs[k]  # step back towards 1 near the ends
            level += sign * np.log(GAIN_STEP)
            steps.append(k)
        out[k] = np.clip(walk + level, lo, hi)
    return np.exp(out), steps


# --------------------------------------------------------------------------------------------- traffic

def _lane_segments(plan: CityPlan):
    """(start, direction, length) of every lane between two intersections inside the built grid."""
    i0, i1, j0, j1 = plan.extent
    g = plan.grid
    for a, b in ([((i, j), (i, j + 1)) for i in range(i0, i1 + 1) for j in range(j0, j1)]
                 + [((i, j), (i + 1, j)) for j in range(j0, j1 + 1) for i in range(i0, i1)]):
        for p, q in ((a, b), (b, a)):
            P, Q = g.node(p), g.node(q)
            d = (Q - P) / np.linalg.norm(Q - P)
            right = np.array([d[1], -d[0]])
            start = P + NODE_CLEAR_M * d + LANE_OFFSET_M * right
            yield start, d, float(np.linalg.norm(Q - P) - 2 * NODE_CLEAR_M)


def _free_runs(tree: cKDTree, start: np.ndarray, d: np.ndarray, length: float, step: float = 0.5):
    """The longest run of car positions along a lane that stay CAR_CLEARANCE_M from the camera's path."""
    if length <= 0:
        return None
    a = np.arange(0.0, length + 1e-9, step)
    n = np.array([-d[1], d[0]])
    along = np.linspace(-CAR_SIZE_M[0] / 2, CAR_SIZE_M[0] / 2, 9)
    offs = np.array([x * d + y * n for x in along for y in (-CAR_SIZE_M[1] / 2, CAR_SIZE_M[1] / 2)])
    pts = start[None, None, :] + a[:, None, None] * d[None, None, :] + offs[None]
    dist, _ = tree.query(pts.reshape(-1, 2), distance_upper_bound=CAR_CLEARANCE_M)  # inf when farther
    free = dist.reshape(len(a), -1).min(axis=1) >= CAR_CLEARANCE_M
    best, run0 = None, None
    for k, f in enumerate(np.append(free, False)):
        if f and run0 is None:
            run0 = k
        elif not f and run0 is not None:
            if best is None or k - run0 > best[1] - best[0]:
                best = (run0, k)
            run0 = None
    return None if best is None else (a[best[0]], a[best[1] - 1])


def _visits(plan: CityPlan, point: np.ndarray, gap: int = 150) -> list[np.ndarray]:
    """The camera's passes by `point` (within 80 m, looking its way): frame runs split at gaps."""
    cam = plan.poses_mc[:, :2, 3]
    fwd = plan.poses_mc[:, :2, 2] / np.linalg.norm(plan.poses_mc[:, :2, 2], axis=1, keepdims=True)
    rel = point - cam
    dist = np.linalg.norm(rel, axis=1)
    seen = np.flatnonzero((dist < 80.0) & (np.einsum("ij,ij->i", rel, fwd) > 0.5 * dist))
    return np.split(seen, np.flatnonzero(np.diff(seen) > gap) + 1) if seen.size else []


def _plan_traffic(plan: CityPlan, rng: np.random.Generator, share: float = 0.7, queue: int = 4) -> list[Vehicle]:
    """Cars on lanes that keep CAR_CLEARANCE_M from the camera's whole path. A lane holds a queue of up to
    `queue` cars waiting at its start; at each pass of the camera the next one drives off (timed to be
    moving while the camera looks its way) and stops behind the ones before it at the lane's end."""
    tree = cKDTree(plan.path.xy)
    cap = 8 + int(plan.path.s[-1] / 60.0)
    spacing = CAR_SIZE_M[0] + 2.3  # front to front in a queue
    out: list[Vehicle] = []

    def r6(x: float) -> float:  # as world.json stores it, so that the json reproduces the boxes exactly
        return round(float(x), 6)

    for start, d, length in _lane_segments(plan):
        pick, a_off = rng.random(), rng.uniform(0, 5)
        when, lead, speed = rng.random(queue), rng.uniform(1, 4, queue), rng.uniform(6, 11, queue)
        run = _free_runs(tree, start, d, length)
        if pick > share or run is None or run[1] - run[0] < 30.0:
            continue
        a0, a1 = run[0] + a_off, run[1]
        visits = _visits(plan, start + 0.5 * (a0 + a1) * d)
        n = min(len(visits), queue, max(1, int((a1 - a0 - 20.0) // (2 * spacing))))
        free_from = -np.inf  # a car drives off once the one before it has stopped
        for q in range(min(n, cap - len(out))):
            seen = visits[q]
            depart = plan.t_k[int(seen[min(int(when[q] * seen.size), seen.size - 1)])] - lead[q]
            if depart < free_from:
                continue
            s0, s1 = a0 + (n - 1 - q) * spacing, a1 - q * spacing
            p0 = start + s0 * d
            car = Vehicle((r6(p0[0]), r6(p0[1])), (r6(d[0]), r6(d[1])), r6(depart), r6(s1 - s0), r6(speed[q]))
            out.append(car)
            free_from = depart + _drive_time(car.distance_m, car.speed_mps) + 1.0
    return out


def _drive_time(length: float, v: float) -> float:
    v = min(v, float(np.sqrt(2.0 * length * CAR_ACCEL * CAR_DECEL / (CAR_ACCEL + CAR_DECEL))))
    return v / CAR_ACCEL / 2 + v / CAR_DECEL / 2 + length / v


def vehicle_boxes(vehicles: list[Vehicle], t: float) -> np.ndarray:
    """(V, 4) per car at time t: footprint centre x, y (map), yaw (rad), distance driven; the box is
    CAR_SIZE_M from the ground up."""
    out = np.zeros((len(vehicles), 4))
    for i, v in enumerate(vehicles):
        s = v.travelled(t)
        out[i] = (v.start[0] + s * v.direction[0], v.start[1] + s * v.direction[1],
                  np.arctan2(v.direction[1], v.direction[0]), s)
    return out


def vehicle_boxes_from_json(info: dict, frame: int) -> np.ndarray:
    """`vehicle_boxes` of frame `frame` from a world.json (its layout's vehicles and fps)."""
    cars = [Vehicle.from_json(d) for d in info["layout"]["vehicles"]]
    return vehicle_boxes(cars, frame / info["fps"])


class _Traffic:
    """Ray casts the cars of one frame (their triangles, moved) and keeps the nearer hits in a cast."""

    def __init__(self, vehicles: list[Vehicle], scene, T_wm: np.ndarray) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.vehicles = vehicles
        self.first = scene.static_triangles
        tris = scene.triangles[self.first:]
        if len(tris) != CAR_TRIANGLES * len(vehicles):
            raise RuntimeError("city scene: moving triangles do not match the cars")
        self.rest = scene.vertices[tris].astype(np.float64)  # (V * 20, 3, 3) world
        R, t = T_wm[:3, :3], T_wm[:3, 3]
        dirs = np.array([[v.direction[0], v.direction[1], 0.0] for v in vehicles]).reshape(-1, 3)
        self.dir_w = dirs @ R.T
        starts = np.array([[v.start[0], v.start[1], 0.8] for v in vehicles]).reshape(-1, 3)
        self.centre_w = starts @ R.T + t

    def overlay(self, r: dict, T_wc: np.ndarray, time_s: float, K: Intrinsics, width: int, height: int) -> None:
        if not self.vehicles:
            return
        shift = np.array([v.travelled(time_s) for v in self.vehicles])[:, None] * self.dir_w
        cam, R = T_wc[:3, 3], T_wc[:3, :3]
        rel = (self.centre_w + shift - cam) @ R  # camera frame
        near = np.flatnonzero((np.linalg.norm(rel, axis=1) < MAX_DEPTH_M) & (rel[:, 2] > -3.0))
        if near.size == 0:
            return
        tri = (near[:, None] * CAR_TRIANGLES + np.arange(CAR_TRIANGLES)[None]).ravel()
        verts = self.rest[tri] + np.repeat(shift[near], CAR_TRIANGLES, axis=0)[:, None, :]
        pix = _covered_pixels(verts.reshape(-1, 3), T_wc, K, width, height)
        if pix.size == 0:
            return
        o3d = self._o3d
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3d.core.Tensor(verts.reshape(-1, 3).astype(np.float32)),
                         o3d.core.Tensor(np.arange(3 * len(tri), dtype=np.uint32).reshape(-1, 3)))
        rays = np.concatenate([np.broadcast_to(cam.astype(np.float32), (pix.size, 3)), r["dirs"][pix]], 1)
        ans = rc.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays, np.float32)))
        t = ans["t_hit"].numpy()
        closer = t < r["t"][pix]  # the static scene's misses are inf
        sel = pix[closer]
        r["t"][sel] = t[closer]
        r["prim"][sel] = (self.first + tri[ans["primitive_ids"].numpy()[closer]]).astype(r["prim"].dtype)
        r["uv"][sel] = ans["primitive_uvs"].numpy()[closer]


def _covered_pixels(pts_w: np.ndarray, T_wc: np.ndarray, K: Intrinsics, width: int, height: int) -> np.ndarray:
    """Flat indices of the image rectangle that the points' projections span (all of it when one is
    near or behind the camera)."""
    p = (pts_w - T_wc[:3, 3]) @ T_wc[:3, :3]
    if (p[:, 2] < 0.2).any():
        u0, u1, v0, v1 = 0, width - 1, 0, height - 1
    else:
        u = K.fx * p[:, 0] / p[:, 2] + K.cx
        v = K.fy * p[:, 1] / p[:, 2] + K.cy
        u0, u1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 1, width - 1)
        v0, v1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 1, height - 1)
    if u0 > u1 or v0 > v1:
        return np.zeros(0, np.int64)
    vv, uu = np.mgrid[v0:v1 + 1, u0:u1 + 1]
    return (vv * width + uu).ravel()


# ------------------------------------------------------------------------------------------------ scene

@dataclass
class _Block:
    x0: float
    x1: float
    y0: float
    y1: float
    kerb: tuple[float, float, float, float]  # corner radii: south-west, south-east, north-east, north-west


def _blocks(plan: CityPlan, rng: np.random.Generator) -> list[_Block]:
    g = plan.grid
    i0, i1, j0, j1 = plan.extent
    out = []
    for i in range(i0, i1):
        for j in range(j0, j1):
            (x0, y0), (x1, y1) = g.node((i, j)), g.node((i + 1, j + 1))
            corners = (((i, j), 1, 1), ((i + 1, j), -1, 1), ((i + 1, j + 1), -1, -1), ((i, j + 1), 1, -1))
            kerb = []
            for n, qx, qy in corners:
                base = rng.uniform(*KERB_RADIUS_M)
                kerb.append(max(base, plan.right_turns.get((n[0], n[1], qx, qy), 0.0) - 5.0))
            out.append(_Block(x0, x1, y0, y1, tuple(kerb)))
    return out


def _block_sides(b: _Block) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, float, float, float, float]]:
    """Per side (anticlockwise from the south): origin on the street's centreline, along, inward, length,
    the kerb radii at its two ends and the block's depth across it."""
    cx, cy = (b.x0 + b.x1) / 2, (b.y0 + b.y1) / 2
    w, h = b.x1 - b.x0, b.y1 - b.y0
    frames = (((cx, b.y0), (1, 0), (0, 1), w, h), ((b.x1, cy), (0, 1), (-1, 0), h, w),
              ((cx, b.y1), (-1, 0), (0, -1), w, h), ((b.x0, cy), (0, -1), (1, 0), h, w))
    return [(np.array(o, float), np.array(d, float), np.array(n, float), float(L), b.kerb[k], b.kerb[(k + 1) % 4],
             float(across)) for k, (o, d, n, L, across) in enumerate(frames)]


def _flat_rects(sb: SceneBuilder, fid: int, rects: list[tuple[float, float, float, float]], z: float) -> None:
    """Axis-aligned rectangles (x0, x1, y0, y1) at height z, all in one texture frame (no seams)."""
    if not rects:
        return
    r = np.asarray(rects, np.float64)
    v = np.stack([np.stack([r[:, 0], r[:, 2]], 1), np.stack([r[:, 1], r[:, 2]], 1),
                  np.stack([r[:, 1], r[:, 3]], 1), np.stack([r[:, 0], r[:, 3]], 1)], 1).reshape(-1, 2)
    v = np.concatenate([v, np.full((len(v), 1), z)], 1)
    q = 4 * np.arange(len(r))[:, None]
    sb.triangles(v, np.concatenate([q + [0, 1, 2], q + [0, 2, 3]]), fid)


def _kerb_fillet(sb: SceneBuilder, fid: int, corner: np.ndarray, qx: int, qy: int, radius: float, z: float) -> None:
    """Asphalt between a block corner's two kerb lines and its rounded kerb (a fan from the corner)."""
    c = corner + radius * np.array([qx, qy], float)
    a0 = np.arctan2(-qy, 0.0)  # from the point on the kerb along x (below or above the centre) ...
    a1 = np.arctan2(0.0, -qx)  # ... to the point on the kerb along y
    da = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
    ang = a0 + da * np.linspace(0.0, 1.0, 12)
    arc = c + radius * np.stack([np.cos(ang), np.sin(ang)], 1)
    v = np.concatenate([corner[None], arc])
    v = np.concatenate([v, np.full((len(v), 1), z)], 1)
    k = np.arange(1, len(arc))
    sb.triangles(v, np.stack([np.zeros_like(k), k, k + 1], 1), fid)


def _roads(sb: SceneBuilder, plan: CityPlan, blocks: list[_Block], rng: np.random.Generator) -> None:
    """Pavement everywhere, asphalt streets and intersections with rounded corners, markings."""
    g = plan.grid
    i0, i1, j0, j1 = plan.extent
    xs = [g.node((i, j0))[0] for i in range(i0, i1 + 1)]
    ys = [g.node((i0, j))[1] for j in range(j0, j1 + 1)]
    hw = STREET_HALF_M
    margin = 250.0
    pave = Material("pavement", 4.0, tuple(rng.uniform(0.9, 1.05, 3)), detail_weight=0.35, detail_size_m=0.8)
    asphalt = Material("asphalt", 3.0, (1.0, 1.0, 1.0), detail_weight=0.35, detail_size_m=0.9)
    paint = Material("paint", 1.0, (1.0, 1.0, 0.97), detail_weight=0.15, detail_size_m=0.5)
    sb.quad([xs[0] - margin, ys[0] - margin, 0.0], [xs[-1] - xs[0] + 2 * margin, 0, 0],
            [0, ys[-1] - ys[0] + 2 * margin, 0], pave, landmark=False)
    road = sb.face([0.0, 0.0, 0.02], [1, 0, 0], [0, 1, 0], asphalt)
    lines = sb.face([0.0, 0.0, 0.03], [1, 0, 0], [0, 1, 0], paint)
    rects = [(x - hw, x + hw, y - hw, y + hw) for x in xs for y in ys]  # intersections
    rects += [(x - hw, x + hw, ya + hw, yb - hw) for x in xs for ya, yb in zip(ys[:-1], ys[1:])]
    rects += [(xa + hw, xb - hw, y - hw, y + hw) for y in ys for xa, xb in zip(xs[:-1], xs[1:])]
    _flat_rects(sb, road, rects, 0.02)
    for b in blocks:
        for k, (corner, qx, qy) in enumerate((((b.x0 + hw, b.y0 + hw), 1, 1), ((b.x1 - hw, b.y0 + hw), -1, 1),
                                              ((b.x1 - hw, b.y1 - hw), -1, -1), ((b.x0 + hw, b.y1 - hw), 1, -1))):
            _kerb_fillet(sb, road, np.array(corner), qx, qy, b.kerb[k], 0.02)
    marks: list[tuple[float, float, float, float]] = []
    for x in xs:
        for ya, yb in zip(ys[:-1], ys[1:]):
            marks += _segment_marks(ya, yb, lambda a0, a1, c0, c1, x=x: (x + c0, x + c1, a0, a1))
    for y in ys:
        for xa, xb in zip(xs[:-1], xs[1:]):
            marks += _segment_marks(xa, xb, lambda a0, a1, c0, c1, y=y: (a0, a1, y + c0, y + c1))
    _flat_rects(sb, lines, marks, 0.03)


def _segment_marks(a: float, b: float, rect) -> list[tuple[float, float, float, float]]:
    """A street between intersections at a and b (along): a dashed centre line, edge lines, and a zebra
    crossing at both ends; `rect(a0, a1, c0, c1)` maps along/across ranges to a map rectangle."""
    hw = STREET_HALF_M
    out = []
    lo, hi = a + hw + 4.0, b - hw - 4.0  # clear of the crossings
    for s in np.arange(lo + 1.0, hi - 3.0, 9.0):  # 3 m dashes every 9 m
        out.append(rect(s, s + 3.0, -0.075, 0.075))
    if hi - lo > 20.0:  # edge lines along the straight kerbs
        for c in (-(hw - 0.3), hw - 0.3):
            out.append(rect(lo + 8.0, hi - 8.0, c - 0.08, c + 0.08))
    for end in (a + hw + 0.5, b - hw - 3.5):  # stripes 0.5 m wide, 3 m long, across the street
        for c in np.arange(-hw + 0.75, hw - 0.5, 1.0):
            out.append(rect(end, end + 3.0, c - 0.25, c + 0.25))
    return out


def _build_city(plan: CityPlan, seed: int, bank: TextureBank | None = None) -> SceneBuilder:
    rng = _rng(seed, "city", 7)
    sb = SceneBuilder(standard_bank(seed) if bank is None else bank)
    mats = _facade_materials(rng)
    blocks = _blocks(plan, rng)
    _roads(sb, plan, blocks, rng)
    front = STREET_HALF_M + SIDEWALK_M
    sides = [s for b in blocks for s in _block_sides(b)]
    st = _Street(sb, [(o, d, n, L) for o, d, n, L, *_ in sides], plan.path.xy[::5])
    for k, (_, _, _, L, r0, r1, across) in enumerate(sides):
        a0, a1 = -L / 2 + STREET_HALF_M + r0, L / 2 - STREET_HALF_M - r1  # clear of the rounded corners
        for spec in _row(rng, a0 + rng.uniform(0.0, 4.0), a1 - rng.uniform(0.0, 4.0), front, +1.0, mats=mats,
                         roof=_roof, max_depth=across / 2 - front - 0.5):
            st.place(k, spec, 1.5)
        for spec in _furniture(rng, a0 + 2.0, a1 - 2.0, +1.0, near=bool(rng.random() < 0.5)):
            st.place(k, spec, 1.0, record=False)
    _edge_of_town(sb, plan, rng, mats, front)
    sb.begin_dynamic()
    paint_rng = _rng(seed, "city", 10)
    for v in plan.vehicles:
        yaw = float(np.arctan2(v.direction[1], v.direction[0]))
        for spec in _car(paint_rng, -CAR_SIZE_M[0] / 2, 0.0):
            c = np.array(v.start) + spec.a * np.array(v.direction)
            sb.box(c, (spec.length, spec.depth, spec.height), yaw, spec.side, spec.top, spec.z0, record=False,
                   landmark=False)
    return sb


def _edge_of_town(sb: SceneBuilder, plan: CityPlan, rng: np.random.Generator, mats, front: float) -> None:
    """Buildings along the outer side of the outermost streets, and a tall, distant skyline beyond."""
    g = plan.grid
    i0, i1, j0, j1 = plan.extent
    (x0, y0), (x1, y1) = g.node((i0, j0)), g.node((i1, j1))
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    sides = [(np.array([cx, y0]), np.array([1.0, 0.0]), np.array([0.0, -1.0]), x1 - x0),
             (np.array([x1, cy]), np.array([0.0, 1.0]), np.array([1.0, 0.0]), y1 - y0),
             (np.array([cx, y1]), np.array([-1.0, 0.0]), np.array([0.0, 1.0]), x1 - x0),
             (np.array([x0, cy]), np.array([0.0, -1.0]), np.array([-1.0, 0.0]), y1 - y0)]
    st = _Street(sb, [(o, d, n, float(L)) for o, d, n, L in sides], plan.path.xy[::5])
    for k, (_, _, _, L) in enumerate(sides):
        for spec in _row(rng, -L / 2 - front - 20.0, L / 2 + front + 20.0, front, +1.0, mats=mats, roof=_roof):
            st.place(k, spec, 1.5)
        for spec in _row(rng, -L / 2 - 80.0, L / 2 + 80.0, front + 45.0, +1.0, length=(12.0, 30.0),
                         depth=(10.0, 20.0), height=(16.0, 45.0), gap_prob=0.3, mats=mats, roof=_roof):
            st.place(k, spec, 10.0)


# ------------------------------------------------------------------------------------------------ world

@dataclass
class CityWorld(SynthWorld):
    """A city drive: renders frame k with the cars where they are at its time and its exposure gain."""

    grey_camera = True

    def render(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        return self.render_pose(self.poses_wc[k], frame=k)

    def render_pose(self, T_wc: np.ndarray, frame: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """RGB and depth at T_wc; with `frame`, the cars of that frame and its gain (else none and 1)."""
        scene = self.scene
        r = scene.cast(T_wc, self.intrinsics, self.width, self.height)
        gain = 1.0
        if frame is not None:
            self._traffic.overlay(r, T_wc, frame / self.fps, self.intrinsics, self.width, self.height)
            gain = float(self.plan.gains[frame])
        return scene.shade(r, self.intrinsics, self.width, self.height, gain)

    @functools.cached_property
    def _traffic(self) -> _Traffic:
        return _Traffic(self.plan.vehicles, self.scene, self.T_wm)

    def vehicle_boxes(self, k: int) -> np.ndarray:
        return vehicle_boxes(self.plan.vehicles, k / self.fps)

    def extra_files(self) -> dict[str, str]:
        return {"exposure.txt": "".join(f"{g:.6f}\n" for g in self.plan.gains)}

    def describe(self) -> dict:
        info = super().describe()
        p: CityPlan = self.plan
        g = p.grid
        i0, i1, j0, j1 = p.extent
        info["layout"] = {
            "kind": "city_grid",
            "frame": "map: x east, y north, z up (T_world_map); intersection (i, j) at (x_i, y_j)",
            "route_mode": p.mode,
            "grid": {"i_range": [i0, i1], "j_range": [j0, j1],
                     "x_m": [round(g.node((i, 0))[0], 4) for i in range(i0, i1 + 1)],
                     "y_m": [round(g.node((0, j))[1], 4) for j in range(j0, j1 + 1)],
                     "street_width_m": 2 * STREET_HALF_M, "lane_offset_m": LANE_OFFSET_M,
                     "sidewalk_m": SIDEWALK_M},
            "route": {"nodes": [list(n) for n in p.nodes], "node_frames": p.node_frames,
                      "start_before_node_m": START_BEFORE_NODE_M, "drive_side": "right",
                      "speed_mps": {"min": round(float(p.speed_k.min()), 4), "max": round(float(p.speed_k.max()), 4),
                                    "mean": round(float(p.speed_k.mean()), 4)}},
            "turns": p.turns,
            "revisits": [{"frames": list(r.frames), "earlier_frames": list(r.earlier), "direction": r.direction}
                         for r in p.revisits],
            "loops_closed": loops_closed(p.revisits),
            "vehicles": [v.to_json() for v in p.vehicles],
            "vehicle_model": {"size_m": list(CAR_SIZE_M), "accel_mps2": CAR_ACCEL, "decel_mps2": CAR_DECEL,
                              "clearance_m": CAR_CLEARANCE_M,
                              "motion": "at rest at start_xy until depart_s, then along direction: accelerate "
                                        "to speed (or less), brake to a stop after distance_m"},
        }
        info["exposure"] = {"file": "exposure.txt", "min": round(float(p.gains.min()), 6),
                            "max": round(float(p.gains.max()), 6), "step_frames": p.gain_steps}
        return info


def build_city(frames: int, seed: int, width: int, height: int, intrinsics: Intrinsics,
               route: str = "auto", fps: float = 10.0) -> CityWorld:
    """Plan a city world (route, poses, cars, exposure); its scene is built on first render."""
    plan = plan_city(frames, seed, route, fps)
    T_wm = np.linalg.inv(plan.poses_mc[0])
    poses_wc = np.einsum("ij,njk->nik", T_wm, plan.poses_mc)
    poses_wc[0] = np.eye(4)
    ends_at_start = frames > 1 and np.linalg.norm(poses_wc[-1, :3, 3]) < 1.0 and \
        poses_wc[-1, :3, 2] @ poses_wc[0, :3, 2] > np.cos(np.radians(10.0))
    return CityWorld("city", seed, frames, width, height, intrinsics, poses_wc, T_wm, fps, bool(ends_at_start),
                     plan, lambda bank=None: _build_city(plan, seed, bank))
