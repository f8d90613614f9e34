"""Map accuracy against a synthetic world's exact geometry: `dinovo eval-map RUN_DIR WORLD_DIR`.

Inputs: a run folder of a run on a world written by `dinovo synth` (WORLD_DIR holds `world.json`,
`poses/00.txt` and `sequences/00/times.txt`; a revisit sequence of `synth/revisit.py` holds them too). From the
run folder: the map (`map.npz`; else `map.ply`; or any PLY given as `map_file`, e.g. `export/map.ply`), the
estimate `trajectory_tum.txt` and `config.yaml` (`data.start` / `data.stride`: which poses-file rows the
run's frames are).

Definitions (every figure in metres of the world):
- **Frame.** The map is moved into the world frame by the Sim(3) that aligns the estimated trajectory onto the
  ground truth, as computed by `evaluation.evaluate` (the ATE's own alignment: Umeyama with scale over the
  time-associated poses). A map file already in the world frame is taken as it is (`map_frame="world"`).
- **Surface.** The world's static triangles, rebuilt from world.json (name, seed, frames, route) without
  textures. Moving geometry (the city's driving cars) is left out: map points on a moving car count as
  errors, since a static map should not hold them. The rebuilt camera path must reproduce the poses file
  (to 1 mm), else world.json belongs to other code or another world, and that is an error.
- **Accuracy.** Per map point the distance to the nearest surface point (open3d
  `RaycastingScene.compute_distance`): median, 90th percentile, mean, max, the fraction of the points within
  0.1, 0.2 and 0.5 m, and the point count.
- **Completeness.** The visible surface is sampled uniformly by area (4 samples per m^2, fixed seed); a
  sample is visible when at least one of up to 200 ground-truth cameras (evenly spaced over the run's frames,
  with the world's intrinsics and image size) has it inside its image, 0.1 to 40 m away, and unoccluded (a
  ray cast from the camera reaches it). Completeness is the fraction of the visible samples that have an
  aligned map point within 0.5 m: the share of the visible surface area the map covers.
- **Consistency** (double walls), where the drive passes a place again: revisits are found on the
  ground-truth path by `synth.city_route.find_revisits` (the rule the city's world.json lists its revisits
  by: at least 150 frames later, within 3 m in the same direction or in the other lane in the opposite one,
  for at least 10 frames). A map point belongs to the pass of the first keyframe that observed it (map.npz;
  points of a map file without observations take the pass of the nearest map.npz point). Each point has a
  signed offset from the surface along the normal of its nearest triangle. For a second-pass point b, its
  neighbourhood is the points whose nearest surface points lie within 1 m of b's, on a surface facing the
  same way (normals within 30 deg); where it holds at least 3 points of each pass (that surface was seen and
  mapped in both), b's gap is |median offset of the second-pass neighbours - median offset of the first-pass
  neighbours|: two copies of a wall d apart give d, while the noise of single points largely cancels.
  Reported: median and 90th percentile of the gaps, the points used, and for reference the median distance
  from those points to the nearest first-pass point (which includes the map's point spacing). Without a
  revisit, consistency is None.
"""
from __future__ import annotations

import functools
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from .errors import DinovoError, TrajectoryError
from .types import Intrinsics

if TYPE_CHECKING:
    import open3d as o3d

    from .map_io import MapData
    from .synth import SynthWorld
    from .synth.city_route import Revisit
    from .trajectory import Trajectory

log = logging.getLogger("dinovo_slam.map_accuracy")

THRESHOLDS_M = (0.1, 0.2, 0.5)  # "fraction within" of the accuracy
COMPLETENESS_RADIUS_M = 0.5
MIN_RANGE_M, MAX_RANGE_M = 0.1, 40.0  # visible surface: how far from a camera
SAMPLES_PER_M2 = 4.0  # surface samples (0.5 m apart on average, the completeness radius)
MAX_SAMPLES = 2_000_000  # fewer per m^2 on huge worlds (long city tours), same definition
MAX_CAMERAS = 200  # cameras that define the visible surface
SAMPLE_SEED = 0
OCCLUSION_TOL_M, OCCLUSION_TOL_REL = 0.01, 1e-3  # a ray reaching within this of a sample sees it
NEIGHBOUR_RADIUS_M = 1.0  # consistency: the surface neighbourhood of a point
MIN_PASS_NEIGHBOURS = 3  # ... points of each pass it must hold
SAME_SURFACE_COS = math.cos(math.radians(30.0))
MAX_CONSISTENCY_POINTS = 20_000  # second-pass points looked at (evenly thinned beyond)
POSE_CHECK_M = 1e-3  # the rebuilt world's camera path against the poses file
PLOT_CLIP_M = 1.0  # the PNG's colour scale ends here
PLOT_FILE = "map_error.png"
METRICS_KEY = "map_accuracy"  # metrics.json: the run's own map
FILES_KEY = "map_accuracy_files"  # metrics.json: other map files (e.g. export/map.ply), by path
MapFrame = Literal["estimate", "world"]


class MapAccuracyError(DinovoError):
    """A run folder without a map or trajectory, a world folder without world.json, or a world that cannot be
    rebuilt as it was rendered."""


# --- the world -----------------------------------------------------------------------------------------------
@dataclass
class World:
    """A synthetic world as the evaluation needs it: static surface (world frame), ground-truth poses of the
    sequence (rows of its poses file, with their times), the cameras' intrinsics and image size."""

    vertices: np.ndarray  # (V, 3)
    triangles: np.ndarray  # (T, 3)
    poses_wc: np.ndarray  # (N, 4, 4)
    times: np.ndarray  # (N,) seconds
    intrinsics: Intrinsics
    width: int
    height: int
    T_world_map: np.ndarray  # map frame (x east, y north, z up) to world: the top view
    folder: Path | None = None
    info: dict[str, Any] = field(default_factory=dict, repr=False)

    @functools.cached_property
    def raycaster(self) -> "o3d.t.geometry.RaycastingScene":
        import open3d as o3d

        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3d.core.Tensor(np.ascontiguousarray(self.vertices, np.float32)),
                         o3d.core.Tensor(np.ascontiguousarray(self.triangles, np.uint32)))
        return rc

    @property
    def gt(self) -> "Trajectory":
        from .trajectory import Trajectory

        return Trajectory(self.times.copy(), self.poses_wc.copy(), True, str(self.folder or "world"))

    @staticmethod
    def from_synth(w: "SynthWorld", frame_order: np.ndarray | None = None) -> "World":
        """From a `synth.SynthWorld` in memory (tests, or a world rebuilt from world.json)."""
        order = np.arange(w.frames) if frame_order is None else np.asarray(frame_order, np.int64)
        verts, tris = w.surface()
        return World(np.asarray(verts, np.float64), np.asarray(tris, np.int64), w.poses_wc[order],
                     np.arange(len(order)) / w.fps, w.intrinsics, w.width, w.height, w.T_wm)


def find_world_dir(data: str | Path) -> Path | None:
    """The folder holding world.json for a data path: the path itself, or one or two levels up (a KITTI
    layout's OUT/sequences/00). None when the data is not a synthetic world."""
    p = Path(data)
    for d in (p, p.parent, p.parent.parent):
        if (d / "world.json").is_file():
            return d
    return None


def load_world(world_dir: str | Path) -> World:
    """Rebuild the world of WORLD_DIR (or of a data path inside it) and read its ground truth."""
    folder = Path(world_dir)
    if not folder.is_dir():
        raise MapAccuracyError(f"world folder not found: {folder}")
    found = find_world_dir(folder)
    if found is None:
        raise MapAccuracyError(f"{folder}: no world.json here or above (a world folder is what `dinovo synth "
                               "WORLD OUT_DIR` wrote: OUT_DIR)")
    info_file = found / "world.json"
    poses = found / "poses" / "00.txt"
    stamp = (poses.stat().st_size, poses.stat().st_mtime_ns) if poses.is_file() else None
    return _load_world_cached(str(info_file.resolve()), info_file.read_text(), stamp)


@functools.lru_cache(maxsize=4)  # a test session or a batch evaluates the same world many times
def _load_world_cached(info_path: str, text: str, _poses_stamp: tuple[int, int] | None) -> World:
    from .synth import build_world
    from .trajectory import read_kitti

    info_file = Path(info_path)
    folder = info_file.parent
    try:
        info = json.loads(text)
        name, seed, frames = str(info["name"]), int(info["seed"]), int(info["frames"])
        width, height = int(info["width"]), int(info["height"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise MapAccuracyError(f"{info_file}: not a synthetic world's world.json ({exc})") from None
    route = info.get("layout", {}).get("route_mode", "auto") if name == "city" else "auto"
    try:
        w = build_world(name, frames, seed, width, height, route=route)
    except ValueError as exc:
        raise MapAccuracyError(f"{info_file}: cannot rebuild the world ({exc})") from None
    # the route frame each sequence frame shows: a revisit repeats frames, a clip is a stretch of the route
    order = info.get("revisit", info.get("clip", {})).get("frame_order", np.arange(frames))
    order = np.asarray(order, np.int64)
    poses_file, times_file = folder / "poses" / "00.txt", folder / "sequences" / "00" / "times.txt"
    for f in (poses_file, times_file):
        if not f.is_file():
            raise MapAccuracyError(f"{folder}: {f.relative_to(folder)} is missing (the world's ground truth)")
    try:
        gt = read_kitti(poses_file, times=times_file)
    except TrajectoryError as exc:
        raise MapAccuracyError(str(exc)) from None
    if len(gt) != len(order) or order.max(initial=0) >= frames:
        raise MapAccuracyError(f"{poses_file}: {len(gt)} poses, world.json describes {len(order)}")
    worst = float(np.abs(gt.positions - w.poses_wc[order, :3, 3]).max()) if len(order) else 0.0
    if worst > POSE_CHECK_M:
        raise MapAccuracyError(f"{info_file}: the rebuilt world's camera path is {worst:.3g} m off {poses_file} "
                               "(rendered by other code, or world.json edited): its geometry cannot be trusted")
    world = World.from_synth(w, order)
    world.times, world.folder, world.info = np.asarray(gt.timestamps, np.float64), folder, info
    return world


# --- accuracy ------------------------------------------------------------------------------------------------
def surface_distance(world: World, points: np.ndarray) -> np.ndarray:
    """Distance (m) of each (N, 3) world-frame point to the nearest static surface point."""
    import open3d as o3d

    if len(points) == 0:
        return np.zeros(0)
    q = o3d.core.Tensor(np.ascontiguousarray(points, np.float32))
    return world.raycaster.compute_distance(q).numpy().astype(np.float64)


def accuracy_figures(dist: np.ndarray) -> dict[str, Any]:
    d = np.asarray(dist, np.float64)
    if d.size == 0:
        return {"points": 0, "median_m": None, "p90_m": None, "mean_m": None, "max_m": None,
                "fraction_within_m": {f"{t:g}": None for t in THRESHOLDS_M}}
    return {"points": int(d.size), "median_m": float(np.median(d)), "p90_m": float(np.percentile(d, 90)),
            "mean_m": float(d.mean()), "max_m": float(d.max()),
            "fraction_within_m": {f"{t:g}": float(np.mean(d <= t)) for t in THRESHOLDS_M}}


# --- completeness --------------------------------------------------------------------------------------------
def camera_rows(n: int, limit: int = MAX_CAMERAS) -> np.ndarray:
    """Evenly spaced rows of n cameras, at most `limit`, first and last included."""
    if n <= limit:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, limit)).astype(np.int64))


def sample_surface(world: World, centres: np.ndarray, max_range: float = MAX_RANGE_M,
                   density: float = SAMPLES_PER_M2, seed: int = SAMPLE_SEED) -> np.ndarray:
    """Points uniform by area on the surface within `max_range` of a camera centre (M, 3); triangles that no
    camera can reach are skipped before sampling (the ground of a street world is a few huge ones)."""
    from scipy.spatial import cKDTree

    v, t = world.vertices, world.triangles
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    centroid = (a + b + c) / 3.0
    reach = np.max(np.linalg.norm(np.stack([a, b, c]) - centroid, axis=2), axis=0)
    tree = cKDTree(centres)
    near, _ = tree.query(centroid)
    keep = np.flatnonzero((near - reach <= max_range) & (area > 0))
    total = float(area[keep].sum())
    rho = min(density, MAX_SAMPLES / total) if total > 0 else density
    rng = np.random.default_rng(seed)
    expected = area[keep] * rho
    counts = np.floor(expected + rng.random(len(keep))).astype(np.int64)
    tri = np.repeat(keep, counts)
    r1, r2 = np.sqrt(rng.random(len(tri))), rng.random(len(tri))
    pts = (1 - r1)[:, None] * a[tri] + (r1 * (1 - r2))[:, None] * b[tri] + (r1 * r2)[:, None] * c[tri]
    dist, _ = tree.query(pts, distance_upper_bound=max_range)
    return pts[np.isfinite(dist)]


def visible(world: World, samples: np.ndarray, cameras_wc: np.ndarray, max_range: float = MAX_RANGE_M) -> np.ndarray:
    """Which samples at least one camera sees (inside its image, in range, unoccluded): (M,) bool."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    seen = np.zeros(len(samples), bool)
    if len(samples) == 0:
        return seen
    K, w, h = world.intrinsics, world.width, world.height
    tree = cKDTree(samples)
    for T in cameras_wc:
        centre, R = T[:3, 3], T[:3, :3]
        idx = np.asarray(tree.query_ball_point(centre, max_range), np.int64)
        idx = idx[~seen[idx]]
        if idx.size == 0:
            continue
        rel = samples[idx] - centre
        pc = rel @ R  # camera frame
        z = pc[:, 2]
        ok = z > MIN_RANGE_M
        u = K.fx * pc[:, 0] / np.where(ok, z, 1.0) + K.cx
        vv = K.fy * pc[:, 1] / np.where(ok, z, 1.0) + K.cy
        ok &= (u >= -0.5) & (u < w - 0.5) & (vv >= -0.5) & (vv < h - 0.5)  # pixel centres at integers
        idx, rel = idx[ok], rel[ok]
        if idx.size == 0:
            continue
        dist = np.linalg.norm(rel, axis=1)
        rays = np.concatenate([np.broadcast_to(centre, rel.shape), rel / dist[:, None]], 1).astype(np.float32)
        t_hit = world.raycaster.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        seen[idx[t_hit >= dist - (OCCLUSION_TOL_M + OCCLUSION_TOL_REL * dist)]] = True
    return seen


def completeness(world: World, points: np.ndarray, cameras_wc: np.ndarray,
                 max_range: float = MAX_RANGE_M, radius: float = COMPLETENESS_RADIUS_M) -> dict[str, Any]:
    """Fraction of the visible surface area (samples seen by `cameras_wc`) within `radius` of a map point."""
    from scipy.spatial import cKDTree

    samples = sample_surface(world, cameras_wc[:, :3, 3], max_range)
    vis = samples[visible(world, samples, cameras_wc, max_range)]
    out: dict[str, Any] = {"fraction": None, "radius_m": radius, "visible_samples": int(len(vis)),
                           "cameras": int(len(cameras_wc)), "max_range_m": max_range,
                           "samples_per_m2": SAMPLES_PER_M2}
    if len(vis) and len(points):
        d, _ = cKDTree(points).query(vis, distance_upper_bound=radius)
        out["fraction"] = float(np.mean(np.isfinite(d)))
    elif len(vis):
        out["fraction"] = 0.0
    return out


# --- consistency ---------------------------------------------------------------------------------------------
def find_passes(world: World, rows: np.ndarray) -> list["Revisit"]:
    """Revisits along the ground-truth path of the frames `rows` (in order): `city_route.Revisit`s whose
    frames index `rows`."""
    from .synth.city_route import find_revisits

    T_mw = np.linalg.inv(world.T_world_map)
    P = world.poses_wc[rows]
    xy = (P[:, :3, 3] @ T_mw[:3, :3].T + T_mw[:3, 3])[:, :2]
    fwd = P[:, :3, 2] @ T_mw[:3, :3].T  # optical axis in the map frame
    return find_revisits(xy, np.arctan2(fwd[:, 1], fwd[:, 0]))


def consistency(world: World, points: np.ndarray, point_rows: np.ndarray, rows: np.ndarray) -> dict[str, Any] | None:
    """The two-pass gap of the map (module docstring); `point_rows`: the poses-file row of each point's
    first observing frame (-1: unknown); `rows`: the rows of the run's frames, in order. None without a
    revisit."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    revisits = find_passes(world, rows) if len(rows) else []
    if not revisits:
        return None
    listing = []
    gaps: list[np.ndarray] = []
    nearest: list[np.ndarray] = []
    for r in revisits:
        b0, b1 = rows[r.frames[0]], rows[r.frames[1]]
        a0, a1 = sorted((rows[r.earlier[0]], rows[r.earlier[1]]))
        in_a = (point_rows >= a0) & (point_rows <= a1)
        in_b = (point_rows >= b0) & (point_rows <= b1)
        entry = {"frames": [int(b0), int(b1)], "earlier_frames": [int(rows[r.earlier[0]]), int(rows[r.earlier[1]])],
                 "direction": r.direction, "first_pass_points": int(in_a.sum()), "second_pass_points": int(in_b.sum()),
                 "points_used": 0}
        listing.append(entry)
        if in_a.sum() < MIN_PASS_NEIGHBOURS or in_b.sum() < MIN_PASS_NEIGHBOURS:
            continue
        pa, pb = points[in_a], points[in_b]
        ans = world.raycaster.compute_closest_points(
            o3d.core.Tensor(np.ascontiguousarray(np.concatenate([pa, pb]), np.float32)))
        q = ans["points"].numpy().astype(np.float64)
        n = ans["primitive_normals"].numpy().astype(np.float64)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        s = np.einsum("ij,ij->i", np.concatenate([pa, pb]) - q, n)  # signed offset along the surface normal
        na = len(pa)
        qa, qb, nA, nB, sA, sB = q[:na], q[na:], n[:na], n[na:], s[:na], s[na:]
        use = np.arange(len(pb))
        if len(use) > MAX_CONSISTENCY_POINTS:
            use = use[np.round(np.linspace(0, len(pb) - 1, MAX_CONSISTENCY_POINTS)).astype(np.int64)]
        near_a = cKDTree(qa).query_ball_point(qb[use], NEIGHBOUR_RADIUS_M)
        near_b = cKDTree(qb).query_ball_point(qb[use], NEIGHBOUR_RADIUS_M)
        g, used = [], []
        for k, i in enumerate(use):
            side = []
            for idx, nn, ss in ((near_a[k], nA, sA), (near_b[k], nB, sB)):
                idx = np.asarray(idx, np.int64)
                c = nn[idx] @ nB[i]
                same = np.abs(c) >= SAME_SURFACE_COS
                side.append(ss[idx[same]] * np.sign(c[same]))  # offsets along b's normal
            if len(side[0]) >= MIN_PASS_NEIGHBOURS and len(side[1]) >= MIN_PASS_NEIGHBOURS:
                g.append(abs(float(np.median(side[1])) - float(np.median(side[0]))))
                used.append(i)
        entry["points_used"] = len(used)
        if used:
            gaps.append(np.asarray(g))
            nearest.append(cKDTree(pa).query(pb[np.asarray(used)])[0])
    out: dict[str, Any] = {"revisits": listing, "points_used": 0, "median_m": None, "p90_m": None,
                           "nearest_median_m": None, "neighbour_radius_m": NEIGHBOUR_RADIUS_M}
    if gaps:
        g_all, n_all = np.concatenate(gaps), np.concatenate(nearest)
        out.update(points_used=int(g_all.size), median_m=float(np.median(g_all)),
                   p90_m=float(np.percentile(g_all, 90)), nearest_median_m=float(np.median(n_all)))
    return out


# --- one map -------------------------------------------------------------------------------------------------
@dataclass
class MapAccuracy:
    figures: dict[str, Any]
    points_w: np.ndarray  # the evaluated points in the world frame
    distances: np.ndarray
    point_rows: np.ndarray | None = None  # poses-file row of each point's first observation (-1: unknown)

    def to_dict(self) -> dict[str, Any]:
        return self.figures


def evaluate_map(world: World, points_w: np.ndarray, *, rows: np.ndarray | None = None,
                 point_rows: np.ndarray | None = None, max_range: float = MAX_RANGE_M) -> MapAccuracy:
    """Accuracy, completeness and consistency of world-frame map points.

    rows: poses-file rows of the run's frames in order (default: every row); the cameras of the visible
    surface and the path the revisits are found on. point_rows: each point's first observing row (-1 =
    unknown); without it there is no consistency figure."""
    pts = np.asarray(points_w, np.float64).reshape(-1, 3)
    finite = np.isfinite(pts).all(axis=1)
    pts = pts[finite]
    rows = np.arange(len(world.poses_wc)) if rows is None else np.asarray(rows, np.int64)
    dist = surface_distance(world, pts)
    figures = accuracy_figures(dist)
    figures["completeness"] = completeness(world, pts, world.poses_wc[rows[camera_rows(len(rows))]], max_range)
    figures["consistency"] = None
    if point_rows is not None:
        point_rows = np.asarray(point_rows, np.int64)[finite]
        figures["consistency"] = consistency(world, pts, point_rows, rows)
    return MapAccuracy(figures, pts, dist, point_rows)


# --- a run folder --------------------------------------------------------------------------------------------
def _selection(run_dir: Path) -> tuple[int, int]:
    """data.start and data.stride of the run (its frame f is poses-file row start + f * stride)."""
    import yaml

    cfg_file = run_dir / "config.yaml"
    if not cfg_file.is_file():
        return 0, 1
    try:
        data = (yaml.safe_load(cfg_file.read_text()) or {}).get("data", {}) or {}
        return int(data.get("start") or 0), int(data.get("stride") or 1)
    except (OSError, ValueError, TypeError, AttributeError, yaml.YAMLError) as exc:
        raise MapAccuracyError(f"{cfg_file}: unreadable ({exc})") from None


def _first_observations(m: "MapData") -> np.ndarray:
    """Per map.npz point, the first keyframe that observed it (-1: none recorded)."""
    none = np.iinfo(np.int64).max
    first = np.full(m.num_points, none, np.int64)
    if m.num_points and len(m.obs_point):
        order = np.argsort(m.point_ids, kind="stable")
        pos = np.clip(np.searchsorted(m.point_ids, m.obs_point, sorter=order), 0, m.num_points - 1)
        ok = m.point_ids[order[pos]] == m.obs_point
        np.minimum.at(first, order[pos[ok]], m.obs_frame[ok])
    first[first == none] = -1
    return first


def read_ply_points(path: Path) -> np.ndarray:
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pc.points, np.float64)
    if pts.size == 0:
        raise MapAccuracyError(f"{path}: no points (not a point-cloud PLY, or an empty one)")
    return pts


def _run_map(run_dir: Path, map_file: str | Path | None) -> tuple[Path, np.ndarray, "MapData | None"]:
    """The map file evaluated, its points (the map's own frame), and map.npz (None when absent)."""
    from .map_io import MAP_FILE, MapFileError, load_map

    npz = None
    if (run_dir / MAP_FILE).is_file():
        try:
            npz = load_map(run_dir / MAP_FILE)
        except MapFileError as exc:
            raise MapAccuracyError(str(exc)) from None
    if map_file is None:
        if npz is not None:
            return run_dir / MAP_FILE, npz.points_w, npz
        if (run_dir / "map.ply").is_file():
            return run_dir / "map.ply", read_ply_points(run_dir / "map.ply"), None
        raise MapAccuracyError(f"{run_dir}: no map.npz or map.ply (runs write them when output.save_map is true "
                               "and the backend is enabled)")
    map_file = Path(map_file)
    if not map_file.is_file():
        raise MapAccuracyError(f"map file not found: {map_file}")
    if map_file.suffix.lower() == ".npz":
        try:
            m = load_map(map_file)
        except MapFileError as exc:
            raise MapAccuracyError(str(exc)) from None
        return map_file, m.points_w, m
    if map_file.suffix.lower() != ".ply":
        raise MapAccuracyError(f"{map_file}: a map is a .ply or a map.npz file")
    return map_file, read_ply_points(map_file), npz


def evaluate_run(run_dir: str | Path, world_dir: str | Path, map_file: str | Path | None = None,
                 map_frame: MapFrame = "estimate", max_range: float = MAX_RANGE_M) -> MapAccuracy:
    """`dinovo eval-map`'s computation: the run's map (or `map_file`) against the world of `world_dir`."""
    from scipy.spatial import cKDTree

    from .evaluation import evaluate
    from .trajectory import read_trajectory

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise MapAccuracyError(f"run folder not found: {run_dir}")
    if map_frame not in ("estimate", "world"):
        raise MapAccuracyError(f"map frame must be estimate or world, not {map_frame!r}")
    path, pts, npz = _run_map(run_dir, map_file)
    world = load_world(world_dir)
    tum = run_dir / "trajectory_tum.txt"
    if not tum.is_file():
        raise MapAccuracyError(f"{run_dir}: no trajectory_tum.txt (the map's alignment comes from it)")
    try:
        est = read_trajectory(tum)
        m = evaluate(est, world.gt)  # the ATE's own Sim(3)
    except TrajectoryError as exc:
        raise MapAccuracyError(f"no Sim(3) alignment of {tum} to {world.folder}: {exc}") from None
    S = m.alignment_sim3

    def to_world(p: np.ndarray) -> np.ndarray:
        return p @ S[:3, :3].T + S[:3, 3]

    pts_w = to_world(pts) if map_frame == "estimate" else np.asarray(pts, np.float64)
    start, stride = _selection(run_dir)
    # the run's frames: poses-file rows whose times the estimate holds
    t_gt = world.times
    near = np.clip(np.searchsorted(t_gt, est.timestamps), 1, max(len(t_gt) - 1, 1))
    near = np.where(np.abs(t_gt[near - 1] - est.timestamps) <= np.abs(t_gt[near] - est.timestamps), near - 1, near)
    rows = np.unique(near[np.abs(t_gt[near] - est.timestamps) <= m.max_time_diff_s])
    point_rows = None
    if npz is not None and npz.num_points:
        first = _first_observations(npz)
        npz_rows = np.where(first >= 0, start + stride * first, -1)
        if path.suffix.lower() == ".npz":
            point_rows = npz_rows
        else:  # a derived map (export): each point takes the pass of the nearest raw map point
            finite = np.isfinite(pts_w).all(axis=1)
            point_rows = np.full(len(pts_w), -1, np.int64)
            if finite.any():
                _, j = cKDTree(to_world(npz.points_w)).query(pts_w[finite])
                point_rows[finite] = npz_rows[j]
    acc = evaluate_map(world, pts_w, rows=rows, point_rows=point_rows, max_range=max_range)
    acc.figures = {"map": _relative(path, run_dir), "world": str(world.folder), "map_frame": map_frame,
                   "sim3_scale": m.scale, "ate_rmse_m": m.ate_rmse_m, **acc.figures}
    return acc


def _relative(path: Path, base: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(Path(base).resolve()))
    except ValueError:
        return str(path)


# --- outputs -------------------------------------------------------------------------------------------------
def plot_map_error(path: str | Path, world: World, acc: MapAccuracy, title: str = "") -> Path:
    """Top view (map frame: x east, y north) of the points coloured by their distance to the surface, over
    the outlines of the world's upright faces and the camera path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    T_mw = np.linalg.inv(world.T_world_map)

    def top(p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, np.float64).reshape(-1, 3) @ T_mw[:3, :3].T + T_mw[:3, 3])[:, :2]

    path_xy = top(world.poses_wc[:, :3, 3])
    lo, hi = path_xy.min(0) - 0.75 * MAX_RANGE_M, path_xy.max(0) + 0.75 * MAX_RANGE_M
    v = world.vertices @ T_mw[:3, :3].T + T_mw[:3, 3]
    tri = world.triangles
    nz = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    upright = np.abs(nz[:, 2]) < 0.3 * np.maximum(np.linalg.norm(nz, axis=1), 1e-12)
    segs = v[tri[upright]][:, :, :2]
    segs = np.concatenate([segs[:, [0, 1]], segs[:, [1, 2]], segs[:, [2, 0]]])
    fig = Figure(figsize=(9.0, 7.0), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.add_collection(LineCollection(segs, colors="0.75", linewidths=0.4, zorder=1))
    xy = top(acc.points_w)
    order = np.argsort(acc.distances)  # the worst points drawn last, on top
    sc = ax.scatter(xy[order, 0], xy[order, 1], c=np.minimum(acc.distances[order], PLOT_CLIP_M), s=1.0,
                    cmap="turbo", vmin=0.0, vmax=PLOT_CLIP_M, linewidths=0, zorder=2)
    ax.plot(path_xy[:, 0], path_xy[:, 1], "-", color="k", lw=0.8, zorder=3, label="camera path (ground truth)")
    fig.colorbar(sc, ax=ax, shrink=0.8, label=f"distance to the surface [m] (clipped at {PLOT_CLIP_M:g})")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")  # the limits stay: far outliers do not shrink the picture
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    f = acc.figures
    line = (f"{f['points']} points: median {_fmt(f['median_m'])} m, p90 {_fmt(f['p90_m'])} m, "
            f"within 0.5 m {_pct(f['fraction_within_m']['0.5'])}")
    ax.set_title("\n".join(t for t in (title, line) if t), fontsize="medium")
    ax.legend(loc="upper right", fontsize="small")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def write_metrics(run_dir: str | Path, acc: MapAccuracy) -> Path:
    """Merge the figures into RUN_DIR/metrics.json (other keys kept): the run's own map under `map_accuracy`,
    another map file under `map_accuracy_files[<its path>]`."""
    from .run_folder import write_json

    run_dir = Path(run_dir)
    target = run_dir / "metrics.json"
    metrics: dict[str, Any] = {}
    if target.is_file():
        try:
            metrics = json.loads(target.read_text())
        except ValueError as exc:
            raise MapAccuracyError(f"{target}: not JSON ({exc}); not overwritten") from None
    name = acc.figures.get("map", "")
    if name in ("map.npz", "map.ply") and acc.figures.get("map_frame") == "estimate":
        metrics[METRICS_KEY] = acc.figures
    else:
        metrics.setdefault(FILES_KEY, {})[name] = acc.figures
    write_json(target, metrics)
    return target


def plot_file(run_dir: Path, map_path: str) -> Path:
    """Where a map's error PNG goes: RUN_DIR/map_error.png for the run's own map, else next to the map
    file as <stem>_error.png (export/map.ply -> export/map_error.png)."""
    p = Path(map_path)
    if p in (Path("map.npz"), Path("map.ply")):
        return Path(run_dir) / PLOT_FILE
    p = p if p.is_absolute() else Path(run_dir) / p
    return p.with_name(f"{p.stem}_error.png")


def run_and_record(run_dir: str | Path, world_dir: str | Path, map_file: str | Path | None = None,
                   map_frame: MapFrame = "estimate", max_range: float = MAX_RANGE_M, *, write: bool = True,
                   plot: bool = True) -> MapAccuracy:
    """evaluate_run, then the PNG (`plot` key of the figures) and the merge into metrics.json."""
    run_dir = Path(run_dir)
    acc = evaluate_run(run_dir, world_dir, map_file, map_frame, max_range)
    if plot:
        png = plot_map_error(plot_file(run_dir, acc.figures["map"]), load_world(world_dir), acc,
                             title=f"{run_dir.name}: {acc.figures['map']}")
        acc.figures["plot"] = _relative(png, run_dir)
    if write:
        write_metrics(run_dir, acc)
    return acc


def _fmt(x: float | None, digits: int = 3) -> str:
    return "x" if x is None else f"{x:.{digits}f}"


def _pct(x: float | None) -> str:
    return "x" if x is None else f"{100.0 * x:.1f} %"


def summary_table(f: dict[str, Any]) -> str:
    """The printed summary of one map's figures."""
    within = f["fraction_within_m"]
    comp = f.get("completeness") or {}
    rows = [("map", f"{f.get('map', '')} ({f.get('map_frame', 'estimate')} frame; Sim(3) scale "
                    f"{_fmt(f.get('sim3_scale'), 4)}, ATE {_fmt(f.get('ate_rmse_m'))} m)"),
            ("points", str(f["points"])),
            ("median distance", f"{_fmt(f['median_m'])} m"),
            ("90th percentile", f"{_fmt(f['p90_m'])} m"),
            ("mean", f"{_fmt(f['mean_m'])} m"),
            *[(f"within {k} m", _pct(v)) for k, v in within.items()],
            ("completeness", f"{_pct(comp.get('fraction'))} of the visible surface within "
                             f"{comp.get('radius_m', COMPLETENESS_RADIUS_M):g} m of a point "
                             f"({comp.get('visible_samples', 0)} samples, {comp.get('cameras', 0)} cameras, "
                             f"range {comp.get('max_range_m', MAX_RANGE_M):g} m)")]
    cons = f.get("consistency")
    if cons is None:
        rows.append(("consistency", "no revisit"))
    else:
        rows.append(("consistency", f"two-pass gap median {_fmt(cons['median_m'])} m, p90 {_fmt(cons['p90_m'])} m "
                                    f"over {cons['points_used']} points of {len(cons['revisits'])} revisit(s); "
                                    f"nearest first-pass point median {_fmt(cons['nearest_median_m'])} m"))
    if f.get("plot"):
        rows.append(("plot", str(f["plot"])))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


__all__ = ["MapAccuracy", "MapAccuracyError", "World", "accuracy_figures", "completeness", "consistency",
           "evaluate_map", "evaluate_run", "find_passes", "find_world_dir", "load_world", "plot_map_error",
           "run_and_record", "sample_surface", "summary_table", "surface_distance", "visible", "write_metrics"]
