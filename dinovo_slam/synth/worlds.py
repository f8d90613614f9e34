"""The three synthetic worlds: their layouts, camera paths and defaults.

Every world is planned in a map frame (x east, y north, z up) and published in the *world frame*, which is
the first camera's frame (KITTI's convention: the first ground-truth pose is the identity; world y points
down, within a degree of gravity, which world.json gives exactly). Randomness comes from three independent streams of the seed (path, layout, textures),
so the camera path does not depend on how the buildings were drawn.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, ClassVar

import numpy as np

from ..types import Intrinsics
from .paths import (DrivePlan, Route, drive_poses, path_length, rounded_rect_route, sweep_poses)
from .scene import GEOMETRY_ONLY, Material, Scene, SceneBuilder, SkyModel
from .textures import TextureBank, standard_bank

WORLDS: tuple[str, ...] = ("driving_loop", "indoor_sweep", "aliasing", "city")
ROUTES: tuple[str, ...] = ("auto", "drive", "tour")  # the city's route modes (city_route.py)


@dataclass(frozen=True)
class WorldDefaults:
    frames: int
    width: int
    height: int
    focal_per_width: float  # fx = fy = focal_per_width * width
    fps: float
    loop: bool
    intrinsics: tuple[float, float, float, float] | None = None  # fx, fy, cx, cy at width x height (else centred)


# KITTI 03+: 1226 x 370, fx = 707.09 -> 640 x 192 at fx = 369; indoor: 640 x 480 at f = 500.
DEFAULTS: dict[str, WorldDefaults] = {
    "driving_loop": WorldDefaults(600, 640, 192, 707.0912 / 1226.0, 10.0, True),
    "indoor_sweep": WorldDefaults(300, 640, 480, 500.0 / 640.0, 30.0, False),
    "aliasing": WorldDefaults(600, 640, 192, 707.0912 / 1226.0, 10.0, True),
    # KITTI 00-02 calibration at its own size
    "city": WorldDefaults(500, 1241, 376, 718.856 / 1241.0, 10.0, False, (718.856, 718.856, 607.1928, 185.2157)),
}
_WORLD_IDS = {name: i + 1 for i, name in enumerate(WORLDS)}
STEP_M = 0.7  # target metres per frame on the street worlds (KITTI-like at 10 Hz)
MIN_LOOP_M = 100.0  # smallest street loop (short sequences get a small block, not a huge stride)
ROAD_HALF_M = 6.0  # road centreline to kerb


def check_world(world: str) -> str:
    if world not in WORLDS:
        raise ValueError(f"unknown synthetic world {world!r}; choose one of: {', '.join(WORLDS)}")
    return world


def _rng(seed: int, world: str, stream: int) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, _WORLD_IDS[world], stream])


# ---------------------------------------------------------------------------------------------- plans

@dataclass
class StreetPlan:
    width: float
    height: float
    radius: float
    route: Route
    poses_mc: np.ndarray
    sides: list[tuple[np.ndarray, np.ndarray, np.ndarray, float]]  # origin, along, outward, straight length
    modules: int = 0  # aliasing: repeated modules per side


@dataclass
class RoomPlan:
    size: tuple[float, float, float]
    poses_mc: np.ndarray
    camera_box: tuple[float, float, float, float]  # x0, x1, y0, y1 kept free of furniture


def _street_sides(width: float, height: float, radius: float):
    hw, hh = width / 2, height / 2
    sides = []
    for o, d in (((0, -hh), (1, 0)), ((hw, 0), (0, 1)), ((0, hh), (-1, 0)), ((-hw, 0), (0, -1))):
        o = np.array(o, float)
        d = np.array(d, float)
        n = np.array([d[1], -d[0]])  # right of the driving direction = outside the loop
        length = (width if d[0] != 0 else height) - 2 * radius
        sides.append((o, d, n, float(length)))
    return sides


def _plan_street(frames: int, seed: int, world: str) -> StreetPlan:
    rng = _rng(seed, world, 1)
    target = max(MIN_LOOP_M, STEP_M * max(frames - 1, 1))
    modules = 0
    if world == "aliasing":
        # a rounded square whose straights hold a whole number of identical modules
        radius = 12.0
        module = 28.0
        modules = max(1, int(round((target / 4 - np.pi * radius / 2) / module)))
        side = modules * module + 2 * radius
        width = height = side
    else:
        radius = float(np.clip(0.035 * target, 8.0, 16.0))
        aspect = rng.uniform(1.3, 1.8)
        total = (target + (8.0 - 2.0 * np.pi) * radius) / 2.0  # width + height
        # the inner block must hold buildings: at least 6 m between the kerb lines' building fronts
        height = max(total / (1 + aspect), 2 * (ROAD_HALF_M + 2.0) + 6.0, 2 * radius + 4.0)
        width = max(total - height, height)
    route = rounded_rect_route(width, height, radius)
    poses = drive_poses(route, frames, rng, DrivePlan(lane_offset_m=2.0))
    return StreetPlan(width, height, radius, route, poses, _street_sides(width, height, radius), modules)


def _plan_room(frames: int, seed: int) -> RoomPlan:
    rng = _rng(seed, "indoor_sweep", 1)
    size = (rng.uniform(7.0, 9.0), rng.uniform(5.6, 7.0), rng.uniform(2.7, 3.1))
    centre = (0.0, -0.15 * size[1], 1.4)
    poses = sweep_poses(frames, rng, centre=centre)
    return RoomPlan(size, poses, (-1.9, 1.9, centre[1] - 0.9, centre[1] + 0.9))


def _plan(world: str, frames: int, seed: int):
    return _plan_room(frames, seed) if world == "indoor_sweep" else _plan_street(frames, seed, world)


# ------------------------------------------------------------------------------------ street builders

def _facade_materials(rng: np.random.Generator) -> list[Material]:
    mats = []
    for i in list(range(6)) * 3:  # windowed facades are the most common
        mats.append(Material(f"facade{i}", rng.uniform(5.5, 7.5), tuple(rng.uniform(0.88, 1.08, 3)),
                             detail_size_m=rng.uniform(0.5, 0.8), detail_weight=0.3))
    for i in list(range(3)) * 2:
        mats.append(Material(f"bricks{i}", rng.uniform(1.8, 2.4), tuple(rng.uniform(0.9, 1.05, 3)),
                             detail_size_m=0.7, detail_weight=0.25))
    for name, size in (("photo_brick", 2.5), ("stone", 4.0), ("fbm0", 6.0), ("fbm2", 6.0), ("wallpaper0", 3.0)):
        mats.append(Material(name, size * rng.uniform(0.85, 1.15), tuple(rng.uniform(0.85, 1.05, 3)),
                             detail_size_m=0.6, detail_weight=0.3))
    murals = ("photo_astronaut", "photo_coffee", "photo_chelsea", "photo_rocket", "photo_hubble_deep_field",
              "photo_immunohistochemistry", "photo_motorcycle", "photo_camera", "photo_coins", "photo_moon",
              "photo_text", "photo_page")
    for name in murals:
        grey = name in ("photo_camera", "photo_coins", "photo_moon", "photo_text", "photo_page")
        tint = tuple(rng.uniform(0.6, 1.1, 3)) if grey else tuple(rng.uniform(0.92, 1.05, 3))
        mats.append(Material(name, rng.uniform(6.0, 11.0), tint, detail_size_m=0.7, detail_weight=0.22))
    return mats


def _roof(rng: np.random.Generator) -> Material:
    name = ("photo_gravel", "stone", "asphalt")[rng.integers(0, 3)]
    return Material(name, 4.0, tuple(rng.uniform(0.75, 0.95, 3)), detail_weight=0.25)


@dataclass
class _BoxSpec:
    a: float  # centre along the side
    b: float  # centre across (outward positive)
    length: float
    depth: float
    height: float
    side: Material
    top: Material | None
    z0: float = 0.0


class _Street:
    """Places boxes given in side-local coordinates (a along, b outward), with a road clearance test."""

    def __init__(self, sb: SceneBuilder, sides: list[tuple[np.ndarray, np.ndarray, np.ndarray, float]],
                 route_xy: np.ndarray) -> None:
        self.sb = sb
        self.sides = sides
        self.route_xy = route_xy

    def to_map(self, side: int, a: float, b: float) -> np.ndarray:
        o, d, n, _ = self.sides[side]
        return o + a * d + b * n

    def clear(self, centre_xy: np.ndarray, half: tuple[float, float], yaw: float, clearance: float) -> bool:
        c, s = np.cos(yaw), np.sin(yaw)
        rel = self.route_xy - centre_xy
        x = rel @ np.array([c, s])
        y = rel @ np.array([-s, c])
        inside = (np.abs(x) < half[0] + clearance) & (np.abs(y) < half[1] + clearance)
        return not bool(inside.any())

    def place(self, side: int, spec: _BoxSpec, clearance: float, record: bool = True) -> bool:
        _, d, _, _ = self.sides[side]
        yaw = float(np.arctan2(d[1], d[0]))
        centre = self.to_map(side, spec.a, spec.b)
        if not self.clear(centre, (spec.length / 2, spec.depth / 2), yaw, clearance):
            return False
        self.sb.box(centre, (spec.length, spec.depth, spec.height), yaw, spec.side, spec.top, spec.z0,
                    record=record)
        return True


def _row(rng, a0: float, a1: float, b_front: float, sign: float, length=(6.0, 20.0), depth=(8.0, 16.0),
         height=(6.0, 24.0), gap_prob=0.2, gap=(3.0, 9.0), setback=1.5, mats=(), roof=None,
         max_depth: float = 1e9) -> list[_BoxSpec]:
    """Buildings side by side from a0 to a1, fronts at |b| >= b_front on the `sign` side of the road."""
    out: list[_BoxSpec] = []
    if max_depth < 2.0:
        return out
    a = a0 + rng.uniform(0.0, 2.0)
    while a < a1 - 3.0:
        if rng.random() < gap_prob:
            a += rng.uniform(*gap)
            continue
        ln = min(rng.uniform(*length), a1 - a)
        dp = min(rng.uniform(*depth), max_depth)
        sb = rng.uniform(0.0, setback)
        h = rng.uniform(*height)
        out.append(_BoxSpec(a + ln / 2, sign * (b_front + sb + dp / 2), ln, dp, h,
                            mats[rng.integers(0, len(mats))], roof(rng) if roof else None))
        a += ln + rng.uniform(0.0, 0.5)
    return out


def _furniture(rng, a0: float, a1: float, sign: float, near: bool) -> list[_BoxSpec]:
    """Poles with lamp arms, trees and parked cars along one kerb."""
    out: list[_BoxSpec] = []
    pole = Material("fbm3", 2.0, (0.75, 0.75, 0.78), detail_weight=0.3, detail_size_m=0.3)
    bark = Material("wood", 1.2, (0.8, 0.75, 0.7), detail_weight=0.3, detail_size_m=0.3)
    leaves = Material("leaves", 1.6, tuple(rng.uniform(0.85, 1.1, 3)), detail_weight=0.3, detail_size_m=0.4)
    a = a0 + rng.uniform(0, 6)
    while a < a1:
        b = sign * (ROAD_HALF_M + 0.6)
        out.append(_BoxSpec(a, b, 0.25, 0.25, 5.5, pole, pole))
        out.append(_BoxSpec(a, b - sign * 0.7, 0.18, 1.2, 0.18, pole, pole, z0=5.3))
        a += rng.uniform(14.0, 24.0)
    a = a0 + rng.uniform(3, 10)
    while a < a1:
        if rng.random() < 0.6:
            b = sign * (ROAD_HALF_M + 1.9)
            out.append(_BoxSpec(a, b, 0.4, 0.4, 2.6, bark, None))
            cs = rng.uniform(2.2, 3.0)
            out.append(_BoxSpec(a, b, cs, cs, rng.uniform(2.0, 3.0), leaves, leaves, z0=2.4))
        a += rng.uniform(9.0, 16.0)
    a = a0 + rng.uniform(0, 4)
    while a < a1 - 4.5:
        if rng.random() < (0.3 if near else 0.55):
            out += _car(rng, a, sign * (ROAD_HALF_M - 1.2))
        a += rng.uniform(6.5, 9.0)
    return out


def _car(rng, a: float, b: float) -> list[_BoxSpec]:
    """A 4.2 x 1.8 x 1.55 m car from a to a + 4.2 along the street: painted body, glass cabin."""
    paints = ("fbm0", "fbm1", "fbm2", "fbm3", "wallpaper1")
    paint = Material(paints[rng.integers(0, len(paints))], 2.5, tuple(rng.uniform(0.5, 1.1, 3)),
                     detail_weight=0.3, detail_size_m=0.3)
    glass = Material("fbm3", 1.5, (0.45, 0.5, 0.6), detail_weight=0.3, detail_size_m=0.3)
    return [_BoxSpec(a + 2.1, b, 4.2, 1.8, 0.95, paint, paint, z0=0.05),
            _BoxSpec(a + 2.0, b, 2.2, 1.55, 0.55, glass, paint, z0=1.0)]


def _ground_and_road(sb: SceneBuilder, st: _Street, plan: StreetPlan, rng) -> None:
    margin = 90.0
    gx, gy = plan.width / 2 + margin, plan.height / 2 + margin
    far = [np.array(p) for p in ((-gx, -gy), (gx, -gy), (gx, gy), (-gx, gy))]
    pave = Material("pavement", 4.0, tuple(rng.uniform(0.9, 1.05, 3)), detail_weight=0.35, detail_size_m=0.8)
    asphalt = Material("asphalt", 3.0, (1.0, 1.0, 1.0), detail_weight=0.35, detail_size_m=0.9)
    paint = Material("paint", 1.0, (1.0, 1.0, 0.97), detail_weight=0.15, detail_size_m=0.5)

    def side_face(i: int, z: float, mat: Material) -> int:
        o, d, n, _ = plan.sides[i]
        return sb.face([o[0], o[1], z], [d[0], d[1], 0.0], [n[0], n[1], 0.0], mat)

    for i in range(4):  # ground: four triangles meeting at the centre, each in its side's texture frame
        a, b = far[i], far[(i + 1) % 4]
        fid = side_face(i, 0.0, pave)
        sb.triangles([[0, 0, 0], [a[0], a[1], 0], [b[0], b[1], 0]], [[0, 1, 2]], fid)

    def sector(xy: np.ndarray) -> np.ndarray:
        x, y = xy[:, 0] / gx, xy[:, 1] / gy
        return np.where(np.abs(y) >= np.abs(x), np.where(y < 0, 0, 2), np.where(x > 0, 1, 3))

    route = plan.route
    # strip vertices: long chords on the straights, short ones in the turns (sagitta under 1 cm)
    kappa = np.abs(route.curvature) + 1e-6
    idx = [0]
    m = len(route.points)
    while True:
        i = idx[-1]
        n = int(20.0 / route.spacing)
        for _ in range(6):  # shrink the chord until the curvature under it allows it
            k_max = kappa[i:min(i + n + 1, m)].max()
            n_new = max(1, int(np.sqrt(8 * 0.01 / k_max) / route.spacing))
            if n_new >= n:
                break
            n = n_new
        j = i + n
        if j >= m - 1:
            break
        idx.append(j)
    idx = np.asarray(idx)
    c, lf = route.points[idx], route.left[idx]

    def strip(b0: float, b1: float, z: float, mat: Material) -> None:
        p0 = c + b0 * lf
        p1 = c + b1 * lf
        q0, q1 = np.roll(p0, -1, 0), np.roll(p1, -1, 0)
        sec = sector(0.5 * (p0 + q1))
        faces = [side_face(i, z, mat) for i in range(4)]
        for i in range(4):
            sel = np.flatnonzero(sec == i)
            if sel.size == 0:
                continue
            v = np.concatenate([p0[sel], q0[sel], q1[sel], p1[sel]])
            v = np.concatenate([v, np.full((len(v), 1), z)], 1)
            k = len(sel)
            j = np.arange(k)
            tris = np.concatenate([np.stack([j, j + k, j + 2 * k], 1), np.stack([j, j + 2 * k, j + 3 * k], 1)])
            sb.triangles(v, tris, faces[i])

    strip(-ROAD_HALF_M, ROAD_HALF_M, 0.02, asphalt)
    for b in (-(ROAD_HALF_M - 0.2), ROAD_HALF_M - 0.2):  # solid edge lines
        strip(b - 0.08, b + 0.08, 0.03, paint)
    # dashed centre line: 3 m dashes every 9 m
    for s0 in np.arange(0.0, route.length - 3.0, 9.0):
        p = route.at(np.array([s0]), route.points)[0]
        t = route.at(np.array([s0]), route.tangent)[0]
        t /= np.linalg.norm(t)
        lf0 = np.array([-t[1], t[0]])
        corner = p - 0.075 * lf0
        sb.quad([corner[0], corner[1], 0.03], [3.0 * t[0], 3.0 * t[1], 0.0], [0.15 * lf0[0], 0.15 * lf0[1], 0.0],
                paint, landmark=False)


def _build_street(plan: StreetPlan, seed: int, world: str, bank: TextureBank | None = None) -> SceneBuilder:
    rng = _rng(seed, world, 2)
    sb = SceneBuilder(standard_bank(seed) if bank is None else bank)
    st = _Street(sb, plan.sides, plan.route.points)
    mats = _facade_materials(rng)
    _ground_and_road(sb, st, plan, rng)
    kerb = ROAD_HALF_M + 2.0  # building fronts at least this far from the centreline
    clearance = ROAD_HALF_M + 1.0
    r = plan.radius
    if world == "aliasing":
        _alias_rows(sb, st, plan, rng, mats, kerb, clearance)
    else:
        for i, (_, _, _, L) in enumerate(plan.sides):
            E = L / 2 + r
            across = plan.height if i % 2 == 0 else plan.width
            for spec in _row(rng, -E - kerb, E + kerb + 12.0, kerb, +1.0, mats=mats, roof=_roof):
                st.place(i, spec, clearance)
            inner_depth = across / 2 - kerb - 0.5
            for spec in _row(rng, -E + kerb, E - kerb, kerb, -1.0, mats=mats, roof=_roof, max_depth=inner_depth,
                             setback=1.0):
                st.place(i, spec, clearance)
            for sign in (+1.0, -1.0):
                for spec in _furniture(rng, -L / 2 + 2.0, L / 2 - 2.0, sign, near=sign > 0):
                    st.place(i, spec, 2.9, record=False)
    _skyline(sb, st, plan, rng, mats, kerb)
    return sb


def _skyline(sb, st: _Street, plan: StreetPlan, rng, mats, kerb: float) -> None:
    """A distant, unique row of tall buildings outside the loop (seen above and between the street rows)."""
    for i, (_, _, _, L) in enumerate(plan.sides):
        E = L / 2 + plan.radius
        for spec in _row(rng, -E - 40.0, E + 40.0, kerb + 32.0, +1.0, length=(12.0, 30.0), depth=(10.0, 20.0),
                         height=(16.0, 45.0), gap_prob=0.3, mats=mats, roof=_roof):
            st.place(i, spec, kerb + 10.0)


def _alias_rows(sb, st: _Street, plan: StreetPlan, rng, mats, kerb: float, clearance: float) -> None:
    """Identical modules on every street, and identical corners: the world repeats every quarter loop
    and every module along a street; only the distant skyline differs between streets."""
    module = (plan.width - 2 * plan.radius) / plan.modules
    outer_mod = _row(rng, 0.0, module, kerb, +1.0, length=(7.0, 12.0), gap_prob=0.1, mats=mats, roof=_roof)
    inner_mod = _row(rng, 0.0, module, kerb, -1.0, length=(7.0, 12.0), gap_prob=0.1, mats=mats, roof=_roof,
                     max_depth=plan.height / 2 - kerb - 0.5, setback=1.0)
    furn_out = _furniture(rng, 0.0, module - 1.0, +1.0, near=True)
    furn_in = _furniture(rng, 0.0, module - 1.0, -1.0, near=False)
    half = (plan.width - 2 * plan.radius) / 2  # half the straight
    E = half + plan.radius
    inner_depth = plan.height / 2 - kerb - 0.5
    corners = (_row(rng, half, E + kerb + 12.0, kerb, +1.0, gap_prob=0.0, mats=mats, roof=_roof)
               + _row(rng, -E - kerb, -half, kerb, +1.0, gap_prob=0.0, mats=mats, roof=_roof)
               + _row(rng, half, E - kerb, kerb, -1.0, gap_prob=0.0, mats=mats, roof=_roof, max_depth=inner_depth)
               + _row(rng, -E + kerb, -half, kerb, -1.0, gap_prob=0.0, mats=mats, roof=_roof,
                      max_depth=inner_depth))
    for i in range(4):
        for m in range(plan.modules):
            a_off = -half + m * module
            for spec in outer_mod + inner_mod:
                st.place(i, _shift(spec, a_off), clearance)
            for spec in furn_out + furn_in:
                st.place(i, _shift(spec, a_off), 2.9, record=False)
        for spec in corners:
            st.place(i, spec, clearance)


def _shift(spec: _BoxSpec, da: float) -> _BoxSpec:
    return _BoxSpec(spec.a + da, spec.b, spec.length, spec.depth, spec.height, spec.side, spec.top, spec.z0)


# -------------------------------------------------------------------------------------- room builder

def _build_room(plan: RoomPlan, seed: int, bank: TextureBank | None = None) -> SceneBuilder:
    rng = _rng(seed, "indoor_sweep", 2)
    sb = SceneBuilder(standard_bank(seed) if bank is None else bank)
    lx, ly, lz = plan.size
    hx, hy = lx / 2, ly / 2
    wall_opts = ("wallpaper0", "wallpaper1", "bricks0", "bricks2", "photo_brick", "stone", "fbm1", "fbm3")
    picks = rng.choice(len(wall_opts), 4, replace=False)
    sizes = {"wallpaper0": 1.4, "wallpaper1": 1.4, "bricks0": 1.8, "bricks2": 1.8, "photo_brick": 1.6,
             "stone": 2.0, "fbm1": 2.0, "fbm3": 2.0}
    walls = [Material(wall_opts[p], sizes[wall_opts[p]] * rng.uniform(0.85, 1.15), tuple(rng.uniform(0.9, 1.05, 3)),
                      detail_size_m=0.25, detail_weight=0.3) for p in picks]
    # walls, textured left to right as seen from inside, v down from the ceiling
    corners = [np.array(c, float) for c in ((-hx, -hy), (-hx, hy), (hx, hy), (hx, -hy))]
    top = np.array([0, 0, lz])
    for i in range(4):
        a, b = corners[i], corners[(i + 1) % 4]
        sb.quad(np.r_[a, lz], np.r_[b - a, 0.0], -top, walls[i])
    floor_name = ("wood", "floor_tiles", "stone")[rng.integers(0, 3)]
    floor = Material(floor_name, {"wood": 2.4, "floor_tiles": 2.4, "stone": 2.5}[floor_name], (1.0, 1.0, 1.0),
                     detail_size_m=0.3, detail_weight=0.3)
    ceiling = Material("pavement", 4.8, (1.05, 1.05, 1.05), detail_size_m=0.4, detail_weight=0.3)
    sb.quad([-hx, -hy, 0.0], [lx, 0, 0], [0, ly, 0], floor)
    sb.quad([-hx, -hy, lz], [lx, 0, 0], [0, ly, 0], ceiling)
    x0, x1, y0, y1 = plan.camera_box

    def free(cx, cy, rx, ry) -> bool:
        inside_room = abs(cx) + rx < hx - 0.02 and abs(cy) + ry < hy - 0.02
        return inside_room and not (cx + rx > x0 and cx - rx < x1 and cy + ry > y0 and cy - ry < y1)

    wood = Material("wood", 1.6, tuple(rng.uniform(0.9, 1.1, 3)), detail_size_m=0.2, detail_weight=0.25)
    # a table north of the camera
    tx, ty = rng.uniform(-0.6, 0.6), y1 + 0.9
    if free(tx, ty, 0.85, 0.5):
        sb.box((tx, ty), (1.6, 0.9, 0.05), 0.0, wood, wood, z0=0.72)
        for sx in (-0.72, 0.72):
            for sy in (-0.38, 0.38):
                sb.box((tx + sx, ty + sy), (0.06, 0.06, 0.72), 0.0, wood, None, record=False)
    photos = ("photo_astronaut", "photo_coffee", "photo_chelsea", "photo_rocket", "photo_motorcycle",
              "photo_immunohistochemistry", "photo_hubble_deep_field", "photo_coins", "photo_camera")
    covers = ("photo_text", "photo_page", "fbm0", "fbm2", "wallpaper1", "photo_gravel", "stone")
    def overlaps(taken: list, box: tuple) -> bool:  # axis-aligned rectangles (a0, a1, b0, b1)
        return any(box[0] < t[1] and t[0] < box[1] and box[2] < t[3] and t[2] < box[3] for t in taken)

    # cabinets and shelves along the north, east and west walls, side by side
    for wall in range(3):
        taken: list = []
        n_items = rng.integers(2, 5)
        for _ in range(n_items):
            length, depth, height = rng.uniform(0.6, 1.6), rng.uniform(0.35, 0.6), rng.uniform(0.6, 2.2)
            name = covers[rng.integers(0, len(covers))]
            mat = Material(name, rng.uniform(0.8, 1.6), tuple(rng.uniform(0.8, 1.1, 3)), detail_size_m=0.2,
                           detail_weight=0.3)
            if wall == 0:
                cx, cy = rng.uniform(-hx + 0.8, hx - 0.8), hy - depth / 2 - 0.04
                yaw, rx, ry = 0.0, length / 2, depth / 2
            else:
                sgn = 1 if wall == 1 else -1
                cx, cy = sgn * (hx - depth / 2 - 0.04), rng.uniform(-hy + 0.8, hy - 0.8)
                yaw, rx, ry = np.pi / 2, depth / 2, length / 2
            along = cx if wall == 0 else cy
            span = (along - length / 2 - 0.02, along + length / 2 + 0.02, 0.0, 1.0)
            if free(cx, cy, rx, ry) and not overlaps(taken, span):
                taken.append(span)
                sb.box((cx, cy), (length, depth, height), yaw, mat, mat)
    # cartons on the floor
    for _ in range(rng.integers(4, 8)):
        s = rng.uniform(0.3, 0.8)
        cx, cy = rng.uniform(-hx + 0.6, hx - 0.6), rng.uniform(-hy + 0.6, hy - 0.6)
        if free(cx, cy, s * 0.75, s * 0.75):
            mat = Material(photos[rng.integers(0, len(photos))], 2 * s, (1.0, 1.0, 1.0), detail_size_m=0.15,
                           detail_weight=0.2)
            sb.box((cx, cy), (s, s * rng.uniform(0.7, 1.0), s * rng.uniform(0.5, 1.0)), rng.uniform(0, np.pi), mat, mat)
    # pictures on the walls: one photograph per frame, 3 cm proud of the wall
    wall_frames = (  # (point on the wall, inward normal, right as seen from inside, half width of the wall)
        (np.array([0.0, hy]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), hx),
        (np.array([hx, 0.0]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), hy),
        (np.array([-hx, 0.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), hy),
    )
    frame = Material("wood", 0.8, (0.6, 0.5, 0.4), detail_size_m=0.1, detail_weight=0.2)
    hung: list[list] = [[], [], []]
    for _ in range(rng.integers(4, 8)):
        wall = int(rng.integers(0, 3))
        base, inward, right, half_wall = wall_frames[wall]
        w = rng.uniform(0.5, 1.2)
        h = w * rng.uniform(0.7, 1.0)
        zc = rng.uniform(1.3, min(2.1, lz - h / 2 - 0.1))
        along = rng.uniform(-half_wall + w, half_wall - w)
        mat = Material(photos[rng.integers(0, len(photos))], w, (1.0, 1.0, 1.0), detail_size_m=0.1,
                       detail_weight=0.15)
        rect = (along - w / 2 - 0.1, along + w / 2 + 0.1, zc - h / 2 - 0.1, zc + h / 2 + 0.1)
        if overlaps(hung[wall], rect):  # pictures never overlap (no coplanar faces anywhere)
            continue
        hung[wall].append(rect)
        c2 = base + along * right + 0.015 * inward
        sb.box(c2, (w + 0.06, 0.03, h + 0.06), float(np.arctan2(right[1], right[0])), frame, frame,
               z0=zc - h / 2 - 0.03, record=False)
        r3 = np.r_[right, 0.0]
        p0 = np.r_[base + along * right + 0.032 * inward, zc] - r3 * (w / 2) + np.array([0.0, 0.0, h / 2])
        sb.quad(p0, r3 * w, [0.0, 0.0, -h], mat)
    # a rug
    rug = Material(("wallpaper0", "fbm2", "photo_immunohistochemistry")[rng.integers(0, 3)], 1.2,
                   (1.0, 1.0, 1.0), detail_size_m=0.15, detail_weight=0.3)
    sb.quad([-1.2, y0 + 0.1, 0.005], [2.4, 0, 0], [0, 1.6, 0], rug)
    return sb


# ----------------------------------------------------------------------------------------------- world

@dataclass
class SynthWorld:
    """A planned world: ground-truth poses (T_wc, world = first camera) and a lazily built scene."""

    name: str
    seed: int
    frames: int
    width: int
    height: int
    intrinsics: Intrinsics
    poses_wc: np.ndarray
    T_wm: np.ndarray  # map (x east, y north, z up) to world
    fps: float
    is_loop: bool
    plan: object
    # builds the scene's faces; given a bank, with it instead of the world's textures (GEOMETRY_ONLY)
    _builder: Callable[..., SceneBuilder] = field(repr=False, default=None)  # type: ignore[assignment]
    _scene: Scene | None = field(repr=False, default=None)
    grey_camera: ClassVar[bool] = False  # the writer adds image_0 (8-bit grey) to image_2

    def extra_files(self) -> dict[str, str]:
        """Further text files for the writer: name (relative to OUT_DIR) -> content."""
        return {}

    @property
    def scene(self) -> Scene:
        if self._scene is None:
            # light from above and to one side; straight overhead in the aliasing world, so that its
            # repeated streets are shaded alike
            sun_m = {"indoor_sweep": (0.25, 0.3, 0.92), "aliasing": (0.0, 0.0, 1.0)}.get(self.name,
                                                                                        (0.35, -0.45, 0.82))
            self._scene = self._builder().build(self.T_wm, SkyModel(sun=sun_m))
        return self._scene

    def surface(self) -> tuple[np.ndarray, np.ndarray]:
        """The static surface in the world frame: vertices (V, 3) and triangles (T, 3). Moving geometry (the
        city's driving cars) is left out. Built without textures when the scene is not built yet (the
        faces and their order do not depend on the texture bank), so it costs a fraction of `scene`."""
        if self._scene is not None:
            s = self._scene
            return s.vertices, s.triangles[:s.static_triangles]
        return self._builder(GEOMETRY_ONLY).geometry(self.T_wm)

    @property
    def path_length_m(self) -> float:
        return path_length(self.poses_wc)

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.frames, dtype=np.float64) / self.fps

    def render(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 (H, W, 3) and depth (H, W) metres of frame k."""
        return self.render_pose(self.poses_wc[k])

    def render_pose(self, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.scene.render(T_wc, self.intrinsics, self.width, self.height)

    def describe(self) -> dict:
        K = self.intrinsics
        gravity = self.T_wm[:3, :3] @ np.array([0.0, 0.0, -1.0])
        info = {
            "name": self.name,
            "seed": self.seed,
            "frames": self.frames,
            "width": self.width,
            "height": self.height,
            "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy},
            "fps": self.fps,
            "path_length_m": round(self.path_length_m, 4),
            "is_loop": self.is_loop,
            "depth_png_scale": 256.0,
            "world_frame": "first camera (x right, y down, z forward); poses are T_wc",
            "gravity_world": [round(float(g), 9) for g in gravity],
            "T_world_map": [[round(float(v), 12) for v in row] for row in self.T_wm],
        }
        plan = self.plan
        if isinstance(plan, StreetPlan):
            info["layout"] = {"kind": "rounded_rectangle_loop", "width_m": plan.width, "height_m": plan.height,
                              "corner_radius_m": plan.radius, "road_centreline_m": round(plan.route.length, 3),
                              "road_half_width_m": ROAD_HALF_M, "repeated_modules_per_street": plan.modules}
        elif isinstance(plan, RoomPlan):
            info["layout"] = {"kind": "room", "size_m": list(plan.size)}
        if self._scene is not None:
            info["triangles"] = int(len(self._scene.triangles))
        return info


def image_size(world: str, width: int | None, height: int | None) -> tuple[int, int]:
    d = DEFAULTS[check_world(world)]
    if width is None and height is None:
        return d.width, d.height
    if width is None:
        width = int(round(height * d.width / d.height))
    if height is None:
        height = int(round(width * d.height / d.width))
    if width < 8 or height < 8:
        raise ValueError(f"image size {width}x{height} is too small (at least 8x8)")
    return int(width), int(height)


def parse_size(text: str) -> tuple[int, int]:
    """'WxH' (e.g. '640x192') -> (W, H); anything else is a ValueError that shows the expected form."""
    parts = str(text).strip().lower().split("x")
    if len(parts) != 2 or not all(p.isdigit() for p in parts):
        raise ValueError(f"image size must look like WxH, e.g. 640x192; got {text!r}")
    w, h = int(parts[0]), int(parts[1])
    if w < 8 or h < 8:
        raise ValueError(f"image size {w}x{h} is too small (at least 8x8)")
    return w, h


def parse_clip(text: str) -> tuple[int, int]:
    """'FIRST:COUNT' -> (first, count)."""
    try:
        first, count = (int(v) for v in text.split(":"))
    except ValueError:
        raise ValueError(f"clip must be FIRST:COUNT (two integers), not {text!r}") from None
    return first, count


def world_intrinsics(world: str, width: int, height: int) -> Intrinsics:
    d = DEFAULTS[check_world(world)]
    if d.intrinsics is not None:  # a real camera's calibration, scaled to the requested size
        return Intrinsics(*d.intrinsics).scaled(width / d.width, height / d.height)
    f = d.focal_per_width * width
    return Intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def build_world(world: str, frames: int | None = None, seed: int = 0, width: int | None = None,
                height: int | None = None, route: str = "auto") -> SynthWorld:
    """Plan a world (poses, intrinsics); its scene (textures, triangles) is built on first render.

    `route` chooses the city's route mode (auto | drive | tour); the other worlds have one route.
    """
    check_world(world)
    if route not in ROUTES:
        raise ValueError(f"unknown route mode {route!r}; choose one of: {', '.join(ROUTES)}")
    if route != "auto" and world != "city":
        raise ValueError(f"route={route!r} applies to the city world only, not {world!r}")
    d = DEFAULTS[world]
    frames = d.frames if frames is None else int(frames)
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    w, h = image_size(world, width, height)
    if world == "city":
        from .city import build_city  # city builds on this module's street helpers

        return build_city(frames, int(seed), w, h, world_intrinsics(world, w, h), route)
    plan = _plan(world, frames, seed)
    poses_mc = plan.poses_mc
    T_wm = np.linalg.inv(poses_mc[0])
    poses_wc = np.einsum("ij,njk->nik", T_wm, poses_mc)
    poses_wc[0] = np.eye(4)
    if d.loop and frames > 1:
        poses_wc[-1] = poses_wc[0]
    builder = (lambda bank=None: _build_room(plan, seed, bank)) if world == "indoor_sweep" else (
        lambda bank=None: _build_street(plan, seed, world, bank))
    return SynthWorld(world, int(seed), frames, w, h, world_intrinsics(world, w, h), poses_wc, T_wm, d.fps,
                      d.loop and frames > 1, plan, builder)


def camera_path(world: str, frames: int | None = None, seed: int = 0) -> np.ndarray:
    """(N, 4, 4) ground-truth T_wc of a world (world = first camera), without building its scene."""
    return build_world(world, frames, seed).poses_wc
