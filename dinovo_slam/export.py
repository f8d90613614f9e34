"""`dinovo export`: the run's final map (the backend's estimate, `map.npz`) as files other tools take.

- `ply`: `map.ply`, the coloured point cloud of the landmarks the map can vouch for; `cameras.ply`, a line set
  holding the camera path and the keyframe frusta (its first K vertices are the K keyframe centres in order,
  then 4 image-corner vertices per drawn frustum); `map.png`, a picture of the map (open3d's offscreen renderer
  where it works, else a matplotlib perspective view); `export_ply.json`, what was removed and why.
- `colmap`: `colmap/cameras.txt, images.txt, points3D.txt` (see colmap_io for the conventions), every landmark.

Which landmarks the PLY keeps is decided from what the map knows about each one (landmark_quality: its
observations, reprojection residuals under the final poses, position uncertainty from its rays, range), not
from the cloud's geometry. Where they go: where the backend put them (its estimate already minimises the
reprojection error under the final poses: re-triangulating them moved the demo map's points by 7 mm median
and the accuracy figures of the kept ones by at most 2 mm). A voxel is optional (off by default: the
landmarks are sparse, so a voxel thins the good parts of the map as much as the bad), given as a fraction of
the map's median landmark range (the map's own scale; monocular units are arbitrary) or in metres for a run
with ground truth (its Sim(3) scale, `sim3_scale` of metrics.json); a voxel keeps its best-determined
landmark (smallest position sigma) instead of averaging, which would blend points of different surfaces.
Statistical outlier removal (open3d) is optional too, after all of that.
"""
from __future__ import annotations

import json
import logging
import math
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .colmap_io import write_colmap
from .errors import DinovoError
from .landmark_quality import FAR_RANGE_FRACTION, WHY, KeepRule, LandmarkStats, judge, landmark_stats, range_limit
from .landmark_quality import summary as landmark_summary
from .map_io import MapData, load_map

log = logging.getLogger("dinovo_slam.export")

OUTLIER_NEIGHBOURS = 20  # statistical outlier removal: neighbours looked at per point
OUTLIER_STD_RATIO = 2.0  # ... a point farther than mean + this x std of the neighbour distances goes
MAX_FRUSTA = 60  # at most this many keyframe frusta are drawn (evenly spaced)
FRUSTUM_FRACTION = 0.02  # frustum depth: this fraction of the camera path's extent
PNG_SIZE = (1280, 960)
VIEW_PERCENTILE = 2.0  # the picture frames the 2-98 percentile of the projected points (and the path)
OPEN3D_RENDER_TIMEOUT_S = 60.0
PATH_RGB = (0.9, 0.1, 0.1)
FRUSTUM_RGB = (0.1, 0.3, 0.9)
METRICS_FILE = "metrics.json"  # a run with ground truth holds its Sim(3) scale here ...
SCALE_KEY = "sim3_scale"  # ... metres per map unit (evaluation.Metrics.scale)
CLOUD_WHY = {"voxel_duplicate": "another landmark of its voxel is better determined (smaller position sigma)",
             "statistical_outlier": f"farther from its {OUTLIER_NEIGHBOURS} nearest neighbours than mean + "
                                    f"{OUTLIER_STD_RATIO:g} std (open3d statistical outlier removal)"}

Renderer = Literal["auto", "open3d", "matplotlib"]


class ExportError(DinovoError):
    """The run folder holds no map, or the requested export cannot be made."""


@dataclass
class ExportOptions:
    landmark_filter: bool = True  # keep only the landmarks landmark_quality.judge keeps
    far_range_fraction: float = FAR_RANGE_FRACTION  # its range limit (x the median range); 0 = no limit
    voxel: float | None = 0.0  # voxel edge as a fraction of the median landmark range; 0 / None = none
    voxel_m: float | None = None  # or in metres (needs the run's Sim(3) scale in metrics.json)
    remove_outliers: bool = False  # open3d statistical outlier removal, last
    renderer: Renderer = "auto"
    png: bool = True


@dataclass
class ExportResult:
    out_dir: Path
    files: dict[str, Path] = field(default_factory=dict)
    points_in: int = 0
    points_out: int = 0
    cameras: int = 0
    renderer: str | None = None
    voxel: float = 0.0  # map units
    report: dict[str, Any] = field(default_factory=dict)  # what was removed and why (ply)

    def summary(self) -> dict:
        return {"out_dir": str(self.out_dir), "files": {k: str(v) for k, v in self.files.items()},
                "points_in": self.points_in, "points_out": self.points_out, "cameras": self.cameras,
                "voxel": self.voxel, "renderer": self.renderer, **self.report}


# --- point cloud -------------------------------------------------------------------------------------------
def robust_extent(points: np.ndarray) -> float:
    """Diagonal of the 5-95 percentile box: far outliers do not set the scale."""
    if points.shape[0] < 2:
        return 0.0
    lo, hi = np.percentile(points, [5, 95], axis=0)
    return float(np.linalg.norm(hi - lo))


def metres_per_unit(run_dir: Path) -> float | None:
    """The run's metric scale (its trajectory's Sim(3) alignment to ground truth), None without one."""
    f = Path(run_dir) / METRICS_FILE
    try:
        scale = json.loads(f.read_text()).get(SCALE_KEY) if f.is_file() else None
    except (OSError, ValueError, AttributeError):
        return None
    return float(scale) if isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0 else None


def voxel_size(opts: ExportOptions, median_range: float, scale: float | None) -> float:
    """The voxel edge in map units (0: none), from a fraction of the median range or from metres."""
    if opts.voxel_m is not None and opts.voxel:
        raise ExportError("give the voxel either as a fraction of the median range or in metres, not both")
    if opts.voxel_m is not None:
        if opts.voxel_m < 0:
            raise ExportError(f"voxel in metres must be >= 0, not {opts.voxel_m}")
        if opts.voxel_m > 0 and scale is None:
            raise ExportError(f"a voxel in metres needs the run's metric scale ({SCALE_KEY} in {METRICS_FILE}: "
                              "runs with ground truth write it); give it as a fraction of the median range")
        return float(opts.voxel_m) / scale if opts.voxel_m > 0 and scale else 0.0
    frac = float(opts.voxel or 0.0)
    if frac < 0:
        raise ExportError(f"voxel must be >= 0, not {frac}")
    return frac * median_range if frac > 0 and math.isfinite(median_range) else 0.0


def best_per_voxel(points: np.ndarray, score: np.ndarray, size: float) -> np.ndarray:
    """Indices of the lowest-score point of each occupied voxel of edge `size` (ascending)."""
    if size <= 0 or len(points) == 0:
        return np.arange(len(points))
    key = np.floor((points - points.min(axis=0)) / size).astype(np.int64)
    _, cell = np.unique(key, axis=0, return_inverse=True)
    cell = cell.ravel()
    order = np.lexsort((score, cell))
    first = order[np.r_[True, cell[order][1:] != cell[order][:-1]]]
    return np.sort(first)


def statistical_inliers(points: np.ndarray) -> np.ndarray:
    """Indices open3d's statistical outlier removal keeps (all of them for tiny clouds)."""
    import open3d as o3d

    if len(points) <= OUTLIER_NEIGHBOURS:
        return np.arange(len(points))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    _, kept = pc.remove_statistical_outlier(nb_neighbors=OUTLIER_NEIGHBOURS, std_ratio=OUTLIER_STD_RATIO)
    return np.sort(np.asarray(kept, np.int64))


@dataclass
class Selection:
    """The rows of the map's points the PLY holds, the voxel used (map units) and the report."""

    rows: np.ndarray
    voxel: float
    report: dict[str, Any]


def select_points(m: MapData, opts: ExportOptions, scale: float | None = None) -> Selection:
    """Landmark rule, then the optional voxel (best landmark per voxel), then optional outlier removal."""
    stats = landmark_stats(m)
    median_range, _ = range_limit(stats, 0.0)
    rows, removed, landmarks = keep_landmarks(stats, opts, scale)
    size = voxel_size(opts, median_range, scale)
    rows, removed["voxel_duplicate"] = _subset(rows, best_per_voxel(m.points_w[rows], stats.sigma_unit[rows], size))
    kept = statistical_inliers(m.points_w[rows]) if opts.remove_outliers else np.arange(len(rows))
    rows, removed["statistical_outlier"] = _subset(rows, kept)
    report: dict[str, Any] = {
        "metres_per_map_unit": scale, "metric_scale_source": f"{METRICS_FILE} {SCALE_KEY}" if scale else None,
        "landmark_filter": landmarks,
        "voxel_m": size * scale if scale else None,
        "voxel_fraction_of_median_range": size / median_range if median_range > 0 else None,
        "removed": removed,  # each removed point once, under the first reason that applies
        "why": {**(WHY if opts.landmark_filter else {}), **CLOUD_WHY}}
    return Selection(rows, size, report)


def keep_landmarks(stats: LandmarkStats, opts: ExportOptions,
                   scale: float | None) -> tuple[np.ndarray, dict[str, int], dict[str, Any] | None]:
    """Rows the landmark rule keeps (all without the filter), the counts per reason, its report."""
    if not opts.landmark_filter:
        return np.arange(stats.num_points), {}, None
    rule = KeepRule(far_range_fraction=opts.far_range_fraction)
    j = judge(stats, rule)
    return np.flatnonzero(j.keep), j.removed(), landmark_summary(stats, j, rule, scale)


def _subset(rows: np.ndarray, kept: np.ndarray) -> tuple[np.ndarray, int]:
    """rows[kept] and how many rows that drops."""
    return rows[kept], int(len(rows) - len(kept))


# --- cameras -----------------------------------------------------------------------------------------------
def frustum_frames(num: int, limit: int = MAX_FRUSTA) -> np.ndarray:
    """Rows of the keyframes that get a frustum: evenly spaced, first and last included."""
    if num <= limit:
        return np.arange(num)
    return np.unique(np.round(np.linspace(0, num - 1, limit)).astype(int))


def camera_lines(m: MapData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, line index pairs and line colours of the camera path and the frusta."""
    centres = m.poses_wc[:, :3, 3] if m.num_frames else np.zeros((0, 3))
    extent = float(np.linalg.norm(np.ptp(centres, axis=0))) if len(centres) > 1 else 1.0
    depth = FRUSTUM_FRACTION * (extent if extent > 0 else 1.0)
    fx, fy, cx, cy = m.intrinsics
    w, h = m.image_size
    corners_px = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    corners_cam = np.stack([(corners_px[:, 0] - cx) / fx, (corners_px[:, 1] - cy) / fy, np.ones(4)], 1) * depth
    verts = [centres]
    lines = [np.stack([np.arange(len(centres) - 1), np.arange(1, len(centres))], 1)] if len(centres) > 1 else []
    colours = [np.tile(PATH_RGB, (max(0, len(centres) - 1), 1))]
    base = len(centres)
    for row in frustum_frames(len(centres)):
        T = m.poses_wc[row]
        verts.append(corners_cam @ T[:3, :3].T + T[:3, 3])
        c = base + np.arange(4)
        lines.append(np.stack([np.full(4, row), c], 1))  # apex to corners
        lines.append(np.stack([c, np.roll(c, -1)], 1))  # the image rectangle
        colours.append(np.tile(FRUSTUM_RGB, (8, 1)))
        base += 4
    V = np.concatenate(verts) if verts else np.zeros((0, 3))
    L = np.concatenate(lines).astype(np.int32) if lines else np.zeros((0, 2), np.int32)
    C = np.concatenate(colours) if colours else np.zeros((0, 3))
    return V, L, C


def write_camera_lines(path: Path, m: MapData) -> Path:
    import open3d as o3d

    V, L, C = camera_lines(m)
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(V), o3d.utility.Vector2iVector(L))
    ls.colors = o3d.utility.Vector3dVector(C)
    if not o3d.io.write_line_set(str(path), ls, write_ascii=False):
        raise ExportError(f"open3d could not write {path}")
    return path


# --- picture -----------------------------------------------------------------------------------------------
def render_matplotlib(path: Path, points: np.ndarray, rgb: np.ndarray, m: MapData,
                      size: tuple[int, int] = PNG_SIZE) -> Path:
    """Perspective view of the points (far first, so near ones are drawn on top) and the camera path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    centres = m.poses_wc[:, :3, 3] if m.num_frames else np.zeros((1, 3))
    down = m.poses_wc[:, :3, 1].mean(axis=0) if m.num_frames else np.array([0.0, 1.0, 0.0])
    up = -down / max(np.linalg.norm(down), 1e-9)
    fwd = m.poses_wc[:, :3, 2].mean(axis=0) if m.num_frames else np.array([0.0, 0.0, 1.0])
    fwd = fwd - up * (fwd @ up)
    fwd = fwd / max(np.linalg.norm(fwd), 1e-9)
    allp = np.concatenate([points, centres]) if len(points) else centres
    target = np.median(allp, axis=0)
    spread = max(robust_extent(allp), 1e-6)
    eye = target - fwd * spread * 0.9 + up * spread * 0.7  # behind and above, looking at the centre
    z_axis = target - eye
    z_axis /= np.linalg.norm(z_axis)
    x_axis = np.cross(z_axis, -up)
    x_axis /= max(np.linalg.norm(x_axis), 1e-9)
    y_axis = np.cross(z_axis, x_axis)
    R = np.stack([x_axis, y_axis, z_axis])  # world -> virtual camera

    def project(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = (P - eye) @ R.T
        z = q[:, 2]
        return q[:, :2] / np.where(z > 1e-6, z, np.nan)[:, None], z

    fig = Figure(figsize=(size[0] / 100, size[1] / 100), dpi=100, facecolor="white")
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_facecolor("white")
    if len(points):
        uv, z = project(points)
        ok = np.isfinite(uv).all(axis=1)
        order = np.argsort(-z[ok])
        ax.scatter(uv[ok][order, 0], -uv[ok][order, 1], c=rgb[ok][order] / 255.0, s=4.0, marker=".",
                   linewidths=0)
    uv_path, _ = project(centres)
    ax.plot(uv_path[:, 0], -uv_path[:, 1], "-", color=PATH_RGB, lw=1.5)
    # frame the bulk of the map and the whole path: a few far points must not shrink the picture
    view = uv_path
    if len(points):
        uv_pts, _ = project(points)
        uv_pts = uv_pts[np.isfinite(uv_pts).all(axis=1)]
        if len(uv_pts):
            lo, hi = np.percentile(uv_pts, [VIEW_PERCENTILE, 100 - VIEW_PERCENTILE], axis=0)
            view = np.concatenate([uv_path, lo[None], hi[None]])
    view = view[np.isfinite(view).all(axis=1)]
    if len(view):
        lo, hi = view.min(axis=0), view.max(axis=0)
        pad = 0.05 * max(float((hi - lo).max()), 1e-9)
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(-hi[1] - pad, -lo[1] + pad)
    ax.set_aspect("equal", adjustable="datalim")
    ax.axis("off")
    fig.savefig(path, format="png")
    return path


_OPEN3D_SCRIPT = """
import sys, numpy as np, open3d as o3d
pts_file, lines_file, png, w, h = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
r = o3d.visualization.rendering.OffscreenRenderer(w, h)
r.scene.set_background([1, 1, 1, 1])
pc = o3d.io.read_point_cloud(pts_file)
ls = o3d.io.read_line_set(lines_file)
mp = o3d.visualization.rendering.MaterialRecord(); mp.shader = "defaultUnlit"; mp.point_size = 2.0
ml = o3d.visualization.rendering.MaterialRecord(); ml.shader = "unlitLine"; ml.line_width = 1.5
r.scene.add_geometry("points", pc, mp)
r.scene.add_geometry("cameras", ls, ml)
box = pc.get_axis_aligned_bounding_box() if len(pc.points) else ls.get_axis_aligned_bounding_box()
r.setup_camera(60.0, box, box.get_center())
o3d.io.write_image(png, r.render_to_image())
"""


def render_open3d(path: Path, ply: Path, cameras_ply: Path, size: tuple[int, int] = PNG_SIZE) -> bool:
    """open3d's offscreen renderer, in a child process: headless machines without EGL/Vulkan fail there
    (sometimes by crashing), never here. True when the PNG was written."""
    try:
        proc = subprocess.run([sys.executable, "-c", _OPEN3D_SCRIPT, str(ply), str(cameras_ply), str(path),
                               str(size[0]), str(size[1])], capture_output=True, text=True,
                              timeout=OPEN3D_RENDER_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        log.info("open3d offscreen rendering timed out; using matplotlib")
        return False
    if proc.returncode != 0 or not path.is_file():
        last = (proc.stderr.strip().splitlines() or ["(no message)"])[-1]
        log.info("open3d offscreen rendering unavailable (%s); using matplotlib", last)
        return False
    return True


# --- the command -------------------------------------------------------------------------------------------
def export_run(run_dir: Path, fmt: Literal["ply", "colmap"] = "ply", out: Path | None = None,
               options: ExportOptions | None = None) -> ExportResult:
    """Export the map of a run folder (or of a `latest` link) into `out` (default RUN_DIR/export)."""
    opts = options or ExportOptions()
    if fmt not in ("ply", "colmap"):
        raise ExportError(f"unknown export format {fmt!r} (ply, colmap)")
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ExportError(f"run folder not found: {run_dir}")
    m = load_map(run_dir)
    if m.num_points == 0 or m.num_frames == 0:
        raise ExportError(f"{run_dir}: the map is empty ({m.num_frames} keyframes, {m.num_points} points)")
    out_dir = Path(out) if out is not None else run_dir / "export"
    out_dir.mkdir(parents=True, exist_ok=True)
    res = ExportResult(out_dir, points_in=m.num_points, cameras=m.num_frames)
    if fmt == "colmap":
        res.files["colmap"] = write_colmap(m, out_dir / "colmap")
        res.points_out = m.num_points
    else:
        _export_ply(m, out_dir, opts, res, metres_per_unit(run_dir))
    (out_dir / f"export_{fmt}.json").write_text(json.dumps(res.summary(), indent=2) + "\n")
    return res


def _export_ply(m: MapData, out_dir: Path, opts: ExportOptions, res: ExportResult, scale: float | None) -> None:
    from .map_io import write_ply

    sel = select_points(m, opts, scale)
    pts, rgb = m.points_w[sel.rows], m.colors[sel.rows]
    res.voxel, res.report, res.points_out = sel.voxel, sel.report, int(len(sel.rows))
    if res.points_out == 0:
        log.warning("the export keeps none of the map's %d landmarks (%s)", m.num_points, sel.report["removed"])
    res.files["map"] = write_ply(out_dir / "map.ply", pts, rgb)
    res.files["cameras"] = write_camera_lines(out_dir / "cameras.ply", m)
    if not opts.png:
        return
    png = out_dir / "map.png"
    if opts.renderer in ("auto", "open3d") and render_open3d(png, res.files["map"], res.files["cameras"]):
        res.renderer = "open3d"
    elif opts.renderer == "open3d":
        raise ExportError("open3d offscreen rendering is not available here (use --renderer matplotlib)")
    else:
        render_matplotlib(png, pts, rgb, m)
        res.renderer = "matplotlib"
    res.files["png"] = png
