"""Routes of the `city` world: a street grid, a route over its intersections and the drive along it.

Map frame: x east, y north, z up (metres). Column streets run north-south at x_i, row streets east-west at
y_j; intersection (i, j) sits at (x_i, y_j). A route is a sequence of neighbouring intersections, driven on
the right-hand lane with 90-degree turns (clothoid-arc-clothoid: the curvature has no jumps) and straights
between; the drive has a smooth random speed profile, slower in turns, and small vibrations.

Two modes:
- `drive`: a walk that turns at (nearly) every intersection and never returns (short sequences);
- `tour`: a ring of blocks driven one way, then (after a detour round a neighbouring block) the other way,
  then the first way again (long sequences): closed loops, stretches driven again in the same and in the
  opposite direction, intersections crossed from three or four directions (tour_waypoints).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


STREET_HALF_M = 6.0  # centreline to kerb (12 m streets)
LANE_OFFSET_M = 2.6  # lane centre right of the centreline: oncoming cars pass the camera > 4 m away
BLOCK_M = (60.0, 140.0)  # kerb-to-kerb block sizes
TURN_RADIUS_M = (10.0, 20.0)
SHARP_RADIUS_M = (6.0, 9.0)
SHARP_SHARE = 0.25  # of the turns
TRANSITION = 0.3  # share of a turn's arc length over which the curvature ramps in (and out)
SPEED_MPS = (8.0, 12.0)  # on straights
MIN_SPEED_MPS = 5.2
LATERAL_ACC = 4.0  # m/s^2 in turns (the speed limit there), accelerations below
ACCEL, DECEL = 1.5, 2.5
START_BEFORE_NODE_M = 45.0  # the first camera is this far before the first intersection
CAMERA_HEIGHT_M = 1.65
PATH_STEP_M = 0.1
TOUR_MIN_FRAMES = 3000  # `auto` chooses the tour from here on
TOUR_SPEED_MPS = 9.0  # to size a tour's ring before its speed profile is known
TOUR_REPEAT_M = 500.0  # of the next cycle that a tour should reach
MODES = ("drive", "tour")

Node = tuple[int, int]


# ------------------------------------------------------------------------------------------------ grid

@dataclass
class Grid:
    """Street lines at xs[i + offset] (columns) and ys[j + offset] (rows); intersection (0, 0) at the origin."""

    xs: np.ndarray
    ys: np.ndarray
    offset: int

    def node(self, n: Node) -> np.ndarray:
        return np.array([self.xs[n[0] + self.offset], self.ys[n[1] + self.offset]])

    def edge_length(self, a: Node, b: Node) -> float:
        return float(np.abs(self.node(b) - self.node(a)).sum())

    def contains(self, n: Node, margin: int = 2) -> bool:
        return max(abs(n[0]), abs(n[1])) <= self.offset - margin


def make_grid(rng: np.random.Generator, lines_each_side: int) -> Grid:
    """Streets at random spacings (blocks of BLOCK_M plus a street), drawn outwards from the origin: a
    larger grid of the same seed extends a smaller one."""
    gaps = rng.uniform(*BLOCK_M, (lines_each_side, 4)) + 2 * STREET_HALF_M  # east, west, north, south

    def lines(plus: np.ndarray, minus: np.ndarray) -> np.ndarray:
        return np.concatenate([-np.cumsum(minus)[::-1], [0.0], np.cumsum(plus)])

    return Grid(lines(gaps[:, 0], gaps[:, 1]), lines(gaps[:, 2], gaps[:, 3]), lines_each_side)


def _left(d: np.ndarray) -> np.ndarray:
    return np.array([-d[1], d[0]])


def _right(d: np.ndarray) -> np.ndarray:
    return np.array([d[1], -d[0]])


# ----------------------------------------------------------------------------------------- route plans

def draw_turn_radius(rng: np.random.Generator) -> float:
    lo, hi = SHARP_RADIUS_M if rng.random() < SHARP_SHARE else TURN_RADIUS_M
    return float(rng.uniform(lo, hi))


def _route_length(grid: Grid, nodes: list[Node]) -> float:
    return sum(grid.edge_length(a, b) for a, b in zip(nodes[:-1], nodes[1:])) - START_BEFORE_NODE_M


def drive_nodes(rng: np.random.Generator, grid: Grid, budget_m: float) -> list[Node]:
    """A walk from (0, 0) heading east that turns left or right at every intersection (after four turns in
    a row it may go straight) and avoids the intersections it has passed."""
    nodes: list[Node] = [(0, 0), (1, 0)]
    heading = (1, 0)
    turns_in_row = 0
    while _route_length(grid, nodes) < budget_m:
        cur = nodes[-1]
        options = [heading, (-heading[1], heading[0]), (heading[1], -heading[0])]  # straight, left, right
        weights = np.array([0.4 if turns_in_row >= 4 else 0.0, 1.0, 1.0])
        nxt = [(cur[0] + d[0], cur[1] + d[1]) for d in options]
        ok = np.array([grid.contains(n) and n not in nodes for n in nxt])
        if not ok.any():  # boxed in: allow passed intersections again
            ok = np.array([grid.contains(n) for n in nxt])
        w = weights * ok
        if w.sum() == 0:
            w = ok.astype(float)
        pick = int(rng.choice(3, p=w / w.sum()))
        turns_in_row = 0 if pick == 0 else turns_in_row + 1
        heading = options[pick]
        nodes.append(nxt[pick])
    return nodes


def tour_waypoints(a: int, h: int) -> list[Node]:
    """One cycle of the tour round ring A = [0, a] x [0, h], from (0, 0) heading east and back there from
    the north, ready for the next cycle. Each revisit of A follows an excursion over three new streets, so
    every one is a loop of its own: A anticlockwise (closing at the start); round the block south-east of A
    into A clockwise (all of A the other way); round the block west of A into three sides of A
    anticlockwise (the same way again); round the block north of A down A's west side (the same way), into
    the next cycle (the same way as the first)."""
    return [(0, 0), (a, 0), (a, h), (0, h), (0, 0),
            (a + 1, 0), (a + 1, -1), (a, -1), (a, 0),
            (0, 0), (0, h), (a, h), (a, 0), (0, 0),
            (-1, 0), (-1, h), (0, h),
            (0, 0), (a, 0), (a, h),
            (a, h + 1), (0, h + 1)]


def _expand(waypoints: list[Node]) -> list[Node]:
    """The intersections passed between consecutive waypoints (on one street each), last one excluded."""
    out: list[Node] = []
    for p, q in zip(waypoints, waypoints[1:] + waypoints[:1]):
        n = abs(q[0] - p[0]) + abs(q[1] - p[1])
        d = (int(np.sign(q[0] - p[0])), int(np.sign(q[1] - p[1])))
        out += [(p[0] + k * d[0], p[1] + k * d[1]) for k in range(n)]
    return out


def tour_nodes(rng: np.random.Generator, grid: Grid, budget_m: float, expected_m: float) -> list[Node]:
    """The tour's cycle on the largest ring that fits `expected_m` with room to drive TOUR_REPEAT_M of the
    next cycle (the long same-direction revisit), repeated up to `budget_m`; mirrored east-west at random."""
    mirror = -1 if rng.random() < 0.5 else 1
    candidates = []
    for a in (1, 2, 3):
        for h in (1, 2, 3):
            cyc = [(mirror * i, j) for i, j in _expand(tour_waypoints(a, h))]
            candidates.append((_route_length(grid, cyc + cyc[:1]) + START_BEFORE_NODE_M, cyc))
    fits = [x for x in candidates if x[0] + TOUR_REPEAT_M <= expected_m]
    if fits:
        best = max(x[0] for x in fits)
        near = [x for x in fits if x[0] >= 0.85 * best]
        cycle = near[int(rng.integers(0, len(near)))][1]
    else:
        cycle = min(candidates, key=lambda x: x[0])[1]
    nodes = list(cycle)
    while _route_length(grid, nodes) < budget_m:
        nodes += cycle
    return nodes + [nodes[0]]


# ---------------------------------------------------------------------------------------- lane geometry

@dataclass(frozen=True)
class TurnProfile:
    """A left turn by 90 degrees from the origin heading +x: samples, curvature, tangent length."""

    xy: np.ndarray
    kappa: np.ndarray
    length: float
    tangent: float  # from the start (and the end) to the corner where the straight lanes meet


@functools.lru_cache(maxsize=256)
def turn_profile(radius: float, step: float = 0.01) -> TurnProfile:
    angle = np.pi / 2
    ramp = TRANSITION * radius * angle
    arc = radius * angle - ramp  # the curvature integral is angle: arc / r + 2 * (ramp / 2) / r
    length = arc + 2 * ramp
    s = np.linspace(0.0, length, int(np.ceil(length / step)) + 1)

    def smoothstep(u: np.ndarray) -> np.ndarray:
        u = np.clip(u, 0.0, 1.0)
        return u * u * (3 - 2 * u)

    kappa = np.minimum(smoothstep(s / ramp), smoothstep((length - s) / ramp)) / radius
    ds = np.diff(s)
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    kappa *= angle / heading[-1]
    heading *= angle / heading[-1]
    x = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(heading[1:]) + np.cos(heading[:-1])) * ds)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(heading[1:]) + np.sin(heading[:-1])) * ds)])
    return TurnProfile(np.stack([x, y], 1), kappa, float(length), float(x[-1]))


@dataclass
class Turn:
    node_index: int  # in the route's node list
    left: bool
    radius: float
    s0: float  # arc length where it starts and ends
    s1: float


@dataclass
class LanePath:
    """The driven lane, sampled every PATH_STEP_M: position, heading, curvature (planned, positive left)."""

    xy: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    node_s: np.ndarray  # arc length where each route node is passed (nan: node 0, behind the start)
    turns: list[Turn]

    @property
    def s(self) -> np.ndarray:
        return np.arange(len(self.xy)) * PATH_STEP_M


def lane_path(grid: Grid, nodes: list[Node], radii: dict[int, float]) -> LanePath:
    """The right-hand lane along `nodes`, from START_BEFORE_NODE_M before nodes[1] to the last node, turning
    at every node where the street changes with radius radii[node index]."""
    P = np.array([grid.node(n) for n in nodes])
    e = np.diff(P, axis=0)
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    pieces: list[np.ndarray] = []
    kappas: list[np.ndarray] = []
    node_s = np.full(len(nodes), np.nan)
    turns: list[Turn] = []
    cur = P[1] - START_BEFORE_NODE_M * e[0] + LANE_OFFSET_M * _right(e[0])
    s = 0.0

    def straight_to(q: np.ndarray, d: np.ndarray) -> None:
        nonlocal cur, s
        length = float((q - cur) @ d)
        if length < -1e-6:
            raise ValueError("city route: two turns overlap (blocks too small for the turn radii)")
        n = max(int(np.ceil(length / PATH_STEP_M)), 1)
        pieces.append(cur + np.outer(np.arange(n) / n * length, d))
        kappas.append(np.zeros(n))
        cur, s = q, s + length

    for k in range(1, len(nodes) - 1):
        e_in, e_out = e[k - 1], e[k]
        if e_in @ e_out > 0.5:  # straight across
            node_s[k] = s + float((P[k] - cur) @ e_in)
            continue
        left = float(e_in[0] * e_out[1] - e_in[1] * e_out[0]) > 0
        corner = P[k] + LANE_OFFSET_M * (_right(e_in) + _right(e_out))
        prof = turn_profile(round(radii[k], 6))
        straight_to(corner - prof.tangent * e_in, e_in)
        side = _left(e_in) if left else -_left(e_in)
        pieces.append(cur + np.outer(prof.xy[:-1, 0], e_in) + np.outer(prof.xy[:-1, 1], side))
        kappas.append(prof.kappa[:-1] * (1.0 if left else -1.0))
        node_s[k] = s + prof.length / 2
        turns.append(Turn(k, left, float(radii[k]), s, s + prof.length))
        cur, s = corner + prof.tangent * e_out, s + prof.length
    straight_to(P[-1] + LANE_OFFSET_M * _right(e[-1]), e[-1])
    node_s[-1] = s
    pts = np.concatenate(pieces + [cur[None]])
    kap = np.concatenate(kappas + [np.zeros(1)])
    # resample uniformly in arc length (chords of at most 0.1 m: the arc length is exact to ~1e-6)
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    q = np.arange(int(chord[-1] / PATH_STEP_M) + 1) * PATH_STEP_M
    xy = np.stack([np.interp(q, chord, pts[:, 0]), np.interp(q, chord, pts[:, 1])], 1)
    return LanePath(xy, _heading(xy), np.interp(q, chord, kap), node_s, turns)


def _heading(xy: np.ndarray) -> np.ndarray:
    d = np.gradient(xy, axis=0)
    return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


def _band_noise(rng: np.random.Generator, x: np.ndarray, rms: float, band: tuple[float, float],
                parts: int = 4) -> np.ndarray:
    """A sum of `parts` sinusoids with random frequencies in `band` (cycles per unit of x) and phases,
    scaled to the given RMS."""
    f = rng.uniform(*band, parts)
    ph = rng.uniform(0, 2 * np.pi, parts)
    a = rng.uniform(0.5, 1.0, parts)
    a *= rms / np.sqrt(0.5 * (a ** 2).sum())
    return (a[None, :] * np.sin(2 * np.pi * np.outer(x, f) + ph[None, :])).sum(axis=1)


def weave(path: LanePath, rng: np.random.Generator, amplitude: float = 0.12) -> LanePath:
    """The driver's small wandering within the lane (at most `amplitude` metres, wavelengths 40-160 m)."""
    w = _band_noise(rng, path.s, 1.0, (1 / 160.0, 1 / 40.0), 3)
    w *= amplitude / max(np.abs(w).max(), 1e-9)
    xy = path.xy + w[:, None] * np.stack([-np.sin(path.heading), np.cos(path.heading)], 1)
    return LanePath(xy, _heading(xy), path.curvature, path.node_s, path.turns)


# ----------------------------------------------------------------------------------------------- timing

def speed_profile(path: LanePath, rng: np.random.Generator) -> np.ndarray:
    """Speed (m/s) at every path sample: a smooth random 8-12 m/s, limited by the lateral acceleration in
    turns (never below MIN_SPEED_MPS) and by the car's acceleration and braking."""
    s = path.s
    g = _band_noise(rng, s, 1.0, (1 / 600.0, 1 / 150.0))
    lo, hi = SPEED_MPS
    v = 0.5 * (lo + hi) + 0.5 * (hi - lo) * np.tanh(g)
    curve = np.sqrt(LATERAL_ACC / np.maximum(np.abs(path.curvature), 1e-9))
    v = np.minimum(v, np.maximum(curve, MIN_SPEED_MPS))
    # v_i^2 <= v_j^2 + 2 a |s_i - s_j| for the neighbours j before (accelerating) and after (braking)
    v2 = v ** 2
    v2 = np.minimum(v2, np.minimum.accumulate((v2 + 2 * DECEL * s)[::-1])[::-1] - 2 * DECEL * s)
    v2 = np.minimum(v2, np.minimum.accumulate(v2 - 2 * ACCEL * s) + 2 * ACCEL * s)
    return np.sqrt(v2)


def arc_time(path: LanePath, speed: np.ndarray) -> np.ndarray:
    """Time (s) at every path sample."""
    dt = PATH_STEP_M / (0.5 * (speed[1:] + speed[:-1]))
    return np.concatenate([[0.0], np.cumsum(dt)])


def vibration(rng: np.random.Generator, t: np.ndarray) -> dict[str, np.ndarray]:
    """Height bob of about 2 cm and 0.3-0.4 degree pitch/roll jitter at 1-4 Hz, a slow pitch variation of
    about half a degree (10-50 s), and a little yaw jitter."""
    deg = np.pi / 180
    return {"height": _band_noise(rng, t, 0.015, (1.0, 3.5)),
            "pitch": _band_noise(rng, t, 0.35 * deg, (1.0, 4.0)) + _band_noise(rng, t, 0.4 * deg, (0.02, 0.1), 3),
            "roll": _band_noise(rng, t, 0.3 * deg, (1.0, 4.0)),
            "yaw": _band_noise(rng, t, 0.12 * deg, (0.3, 1.5))}


def frame_poses(path: LanePath, s_k: np.ndarray, shake: dict[str, np.ndarray]) -> np.ndarray:
    """(N, 4, 4) T_mc at arc lengths s_k, looking along the path, with the shake added."""
    n = len(s_k)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.interp(s_k, path.s, path.xy[:, 0])
    T[:, 1, 3] = np.interp(s_k, path.s, path.xy[:, 1])
    T[:, 2, 3] = CAMERA_HEIGHT_M + shake["height"]
    T[:, :3, :3] = camera_rotations(np.interp(s_k, path.s, path.heading) + shake["yaw"], shake["pitch"],
                                    shake["roll"])
    return T


def camera_rotations(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """paths.camera_rotation for arrays of angles: (N, 3, 3) R_mc."""
    n = len(yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    level = np.zeros((n, 3, 3))
    level[:, :, 0] = np.stack([s, -c, np.zeros(n)], 1)  # right
    level[:, 2, 1] = -1.0  # down
    level[:, :, 2] = np.stack([c, s, np.zeros(n)], 1)  # forward
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Rx = np.zeros((n, 3, 3))
    Rx[:, 0, 0], Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = 1.0, cp, -sp, sp, cp
    Rz = np.zeros((n, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = cr, -sr, sr, cr, 1.0
    return level @ Rx @ Rz


# --------------------------------------------------------------------------------------------- revisits

@dataclass
class Revisit:
    frames: tuple[int, int]  # this stretch, first and last frame
    earlier: tuple[int, int]  # the frames it passes again, matched to its first and last frame
    direction: str  # same | opposite

    @property
    def length(self) -> int:
        return self.frames[1] - self.frames[0] + 1


def find_revisits(xy: np.ndarray, yaw: np.ndarray, min_gap: int = 150, same_m: float = 3.0,
                  opposite_m: float = 2 * LANE_OFFSET_M + 1.5, heading_deg: float = 20.0,
                  min_frames: int = 10, bridge: int = 40) -> list[Revisit]:
    """Stretches of frames that pass the place of frames at least `min_gap` earlier: within `same_m` and
    `heading_deg` (same direction) or within `opposite_m` (the other lane) and `heading_deg` of a
    half-turn. The earlier frames matched move on steadily; a stretch bridges up to `bridge` frames
    without a match (a corner, turned at another radius) and ends where the match jumps to another visit."""
    n = len(xy)
    near = cKDTree(xy).query_ball_point(xy, opposite_m)
    kind = np.zeros(n, np.int64)  # 0 none, 1 same, -1 opposite
    match = np.full(n, -1, np.int64)
    last = {1: -10 ** 9, -1: -10 ** 9}  # last frame matched in each direction
    cos_tol = np.cos(np.radians(heading_deg))
    for k in range(n):
        cand = np.array([j for j in near[k] if j <= k - min_gap], np.int64)
        if cand.size == 0:
            continue
        c = np.cos(yaw[k] - yaw[cand])
        dist = np.linalg.norm(xy[cand] - xy[k], axis=1)
        for sign, ok in ((1, (c >= cos_tol) & (dist <= same_m)), (-1, c <= -cos_tol)):
            if not ok.any():
                continue
            js = cand[ok]
            j = int(js.max())  # the latest visit, unless one continues the current stretch
            gap = k - last[sign]
            if gap <= bridge + 1:
                want = match[last[sign]] + sign * gap
                best = int(js[np.argmin(np.abs(js - want))])
                if abs(best - want) <= _drift(gap):
                    j = best
            kind[k], match[k], last[sign] = sign, j, k
            break
    return _stretches(kind, match, min_frames, bridge)


def _drift(gap: int) -> float:
    """How far (frames) a matched earlier frame may stray from steady progress over `gap` frames."""
    return 4.0 + 0.35 * (gap - 1)


def _stretches(kind: np.ndarray, match: np.ndarray, min_frames: int, bridge: int) -> list[Revisit]:
    out: list[Revisit] = []
    n = len(kind)
    k = 0
    while k < n:
        if kind[k] == 0:
            k += 1
            continue
        sign, k1, nxt = int(kind[k]), k, k + 1
        while nxt < n and nxt - k1 <= bridge + 1:
            if kind[nxt] == sign:
                if abs(match[nxt] - match[k1] - sign * (nxt - k1)) <= _drift(nxt - k1):
                    k1 = nxt
                elif nxt == k1 + 1:
                    break  # the next frame passes another visit: a stretch of its own
            nxt += 1
        if k1 - k + 1 >= min_frames:
            out.append(Revisit((k, k1), (int(match[k]), int(match[k1])), "same" if sign > 0 else "opposite"))
        k = k1 + 1
    return out


def loops_closed(revisits: list[Revisit], merge_gap: int = 60) -> int:
    """Revisit events: stretches less than `merge_gap` frames apart count once."""
    events, last = 0, -10 ** 9
    for r in sorted(revisits, key=lambda r: r.frames[0]):
        if r.frames[0] - last > merge_gap:
            events += 1
        last = max(last, r.frames[1])
    return events


def tour_ok(revisits: list[Revisit], stretch_frames: int = 300, loops: int = 4) -> bool:
    """The long tour's promise: `loops` closed loops and a stretch of `stretch_frames` driven again in the
    same and one in the opposite direction."""
    longest = {d: max([r.length for r in revisits if r.direction == d], default=0) for d in ("same", "opposite")}
    return loops_closed(revisits) >= loops and min(longest.values()) >= stretch_frames
