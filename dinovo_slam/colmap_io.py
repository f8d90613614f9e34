"""The COLMAP text model (cameras.txt, images.txt, points3D.txt): a writer for our maps and a parser.

COLMAP's conventions, which differ from ours at this boundary only:
- images.txt holds world-to-camera poses (QW QX QY QZ TX TY TZ of T_cw), Hamilton quaternion, w first;
- pixel coordinates put the centre of the top-left pixel at (0.5, 0.5); ours at (0, 0). cx, cy and every
  2-D point are shifted by +0.5 on writing and back on reading;
- ids start at 1: image id = frame id + 1, 3-D point id = patch id + 1.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import DinovoError
from .map_io import MapData

PIXEL_SHIFT = 0.5  # COLMAP pixel centre convention minus ours
CAMERA_ID = 1  # one shared pinhole camera


class ColmapFormatError(DinovoError):
    """A COLMAP text model file is missing or malformed (the message names the file and line)."""


@dataclass
class ColmapCamera:
    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray


@dataclass
class ColmapImage:
    image_id: int
    qvec: np.ndarray  # (4,) w x y z of R_cw
    tvec: np.ndarray  # (3,) t_cw
    camera_id: int
    name: str
    xys: np.ndarray  # (N, 2) COLMAP pixel coordinates
    point3d_ids: np.ndarray  # (N,) -1 = no 3-D point

    def T_cw(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = quat_to_rot(self.qvec), self.tvec
        return T

    def T_wc(self) -> np.ndarray:
        T = self.T_cw()
        R, t = T[:3, :3], T[:3, 3]
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = R.T, -R.T @ t
        return out


@dataclass
class ColmapPoint:
    point_id: int
    xyz: np.ndarray
    rgb: np.ndarray
    error: float
    image_ids: np.ndarray
    point2d_idxs: np.ndarray


@dataclass
class ColmapModel:
    cameras: dict[int, ColmapCamera] = field(default_factory=dict)
    images: dict[int, ColmapImage] = field(default_factory=dict)
    points: dict[int, ColmapPoint] = field(default_factory=dict)


# --- rotations ---------------------------------------------------------------------------------------------
def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix, w >= 0 (Shepperd's method, stable for all R)."""
    m = np.asarray(R, np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


# --- writer ------------------------------------------------------------------------------------------------
def image_name(frame_id: int) -> str:
    return f"{int(frame_id):06d}.png"


def _reprojection_errors(m: MapData) -> np.ndarray:
    """Mean reprojection error (px) of each point over its observations (COLMAP's ERROR column)."""
    fx, fy, cx, cy = m.intrinsics
    frame_row = {int(f): i for i, f in enumerate(m.frame_ids)}
    point_row = {int(p): i for i, p in enumerate(m.point_ids)}
    T_cw = np.linalg.inv(m.poses_wc) if m.num_frames else np.zeros((0, 4, 4))
    fi = np.array([frame_row[int(f)] for f in m.obs_frame], np.int64)
    pi = np.array([point_row[int(p)] for p in m.obs_point], np.int64)
    err_sum = np.zeros(m.num_points)
    count = np.zeros(m.num_points)
    if fi.size:
        Pc = np.einsum("nij,nj->ni", T_cw[fi, :3, :3], m.points_w[pi]) + T_cw[fi, :3, 3]
        z = np.where(np.abs(Pc[:, 2]) > 1e-12, Pc[:, 2], 1e-12)
        uv = np.stack([fx * Pc[:, 0] / z + cx, fy * Pc[:, 1] / z + cy], axis=1)
        e = np.linalg.norm(uv - m.obs_xy, axis=1)
        np.add.at(err_sum, pi, e)
        np.add.at(count, pi, 1.0)
    return np.where(count > 0, err_sum / np.maximum(count, 1), 0.0)


def write_colmap(m: MapData, out_dir: Path) -> Path:
    """Write the map as a COLMAP text model into `out_dir` (created); returns it."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fx, fy, cx, cy = (float(v) for v in m.intrinsics)
    w, h = (int(v) for v in m.image_size)
    (out_dir / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"# Number of cameras: 1\n"
        f"{CAMERA_ID} PINHOLE {w} {h} {fx!r} {fy!r} {cx + PIXEL_SHIFT!r} {cy + PIXEL_SHIFT!r}\n")

    # the observations of each frame, in a fixed order: POINT2D_IDX is the place in that frame's list
    order = np.lexsort((m.obs_point, m.obs_frame))
    obs_frame, obs_point, obs_xy = m.obs_frame[order], m.obs_point[order], m.obs_xy[order]
    starts = np.searchsorted(obs_frame, m.frame_ids, side="left")
    ends = np.searchsorted(obs_frame, m.frame_ids, side="right")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {m.num_frames}, mean observations per image: "
             f"{obs_frame.size / max(1, m.num_frames):.2f}"]
    tracks: dict[int, list[tuple[int, int]]] = {int(p): [] for p in m.point_ids}
    for k, f in enumerate(m.frame_ids):
        T_cw = np.linalg.inv(m.poses_wc[k])
        q, t = rot_to_quat(T_cw[:3, :3]), T_cw[:3, 3]
        image_id = int(f) + 1
        lines.append(f"{image_id} {' '.join(repr(float(v)) for v in q)} {' '.join(repr(float(v)) for v in t)} "
                     f"{CAMERA_ID} {image_name(int(f))}")
        pts = []
        for idx, j in enumerate(range(starts[k], ends[k])):
            x, y = obs_xy[j] + PIXEL_SHIFT
            pid = int(obs_point[j])
            pts.append(f"{float(x)!r} {float(y)!r} {pid + 1}")
            tracks[pid].append((image_id, idx))
        lines.append(" ".join(pts))
    (out_dir / "images.txt").write_text("\n".join(lines) + "\n")

    errors = _reprojection_errors(m)
    mean_track = obs_point.size / max(1, m.num_points)
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {m.num_points}, mean track length: {mean_track:.2f}"]
    for i, p in enumerate(m.point_ids):
        x, y, z = (float(v) for v in m.points_w[i])
        r, g, b = (int(v) for v in m.colors[i])
        track = " ".join(f"{a} {b_}" for a, b_ in tracks[int(p)])
        lines.append(f"{int(p) + 1} {x!r} {y!r} {z!r} {r} {g} {b} {float(errors[i]):.6g} {track}".rstrip())
    (out_dir / "points3D.txt").write_text("\n".join(lines) + "\n")
    return out_dir


# --- parser ------------------------------------------------------------------------------------------------
def _data_lines(path: Path, keep_blank: bool = False):
    if not path.is_file():
        raise ColmapFormatError(f"COLMAP model file not found: {path}")
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        s = line.strip()
        if s.startswith("#") or (not s and not keep_blank):
            continue
        yield n, s


def _numbers(path: Path, n: int, tokens: list[str], kind=float) -> list:
    try:
        return [kind(t) for t in tokens]
    except ValueError:
        raise ColmapFormatError(f"{path}:{n}: expected numbers, got {' '.join(tokens)!r}") from None


def read_cameras(path: Path) -> dict[int, ColmapCamera]:
    out = {}
    for n, s in _data_lines(path):
        tok = s.split()
        if len(tok) < 5:
            raise ColmapFormatError(f"{path}:{n}: a camera line needs CAMERA_ID MODEL WIDTH HEIGHT PARAMS")
        cid, w, h = _numbers(path, n, [tok[0], tok[2], tok[3]], int)
        out[cid] = ColmapCamera(cid, tok[1], w, h, np.array(_numbers(path, n, tok[4:])))
    return out


def read_images(path: Path) -> dict[int, ColmapImage]:
    out = {}
    lines = list(_data_lines(path, keep_blank=True))
    while lines and not lines[0][1]:  # blank lines before the first image are no image
        lines.pop(0)
    if len(lines) % 2 == 1 and not lines[-1][1]:
        lines.pop()
    if len(lines) % 2:
        raise ColmapFormatError(f"{path}: images take two lines each; the last image has one")
    for (n, head), (n2, pts) in zip(lines[0::2], lines[1::2]):
        tok = head.split()
        if len(tok) < 10:
            raise ColmapFormatError(f"{path}:{n}: an image line needs IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
        iid, cid = _numbers(path, n, [tok[0], tok[8]], int)
        vals = _numbers(path, n, tok[1:8])
        p = pts.split()
        if len(p) % 3:
            raise ColmapFormatError(f"{path}:{n2}: POINTS2D must be triples (X, Y, POINT3D_ID)")
        arr = np.array(_numbers(path, n2, p), dtype=np.float64).reshape(-1, 3)
        out[iid] = ColmapImage(iid, np.array(vals[:4]), np.array(vals[4:7]), cid, " ".join(tok[9:]),
                               arr[:, :2].copy(), arr[:, 2].astype(np.int64))
    return out


def read_points3d(path: Path) -> dict[int, ColmapPoint]:
    out = {}
    for n, s in _data_lines(path):
        tok = s.split()
        if len(tok) < 8 or (len(tok) - 8) % 2:
            raise ColmapFormatError(f"{path}:{n}: a point line needs POINT3D_ID X Y Z R G B ERROR and pairs")
        pid = _numbers(path, n, tok[:1], int)[0]
        xyz = np.array(_numbers(path, n, tok[1:4]))
        rgb = np.array(_numbers(path, n, tok[4:7], int), dtype=np.uint8)
        err = _numbers(path, n, tok[7:8])[0]
        track = np.array(_numbers(path, n, tok[8:], int), dtype=np.int64).reshape(-1, 2)
        out[pid] = ColmapPoint(pid, xyz, rgb, err, track[:, 0].copy(), track[:, 1].copy())
    return out


def read_colmap(model_dir: Path) -> ColmapModel:
    """Parse a COLMAP text model folder; ColmapFormatError names the file and line of a bad entry."""
    d = Path(model_dir)
    return ColmapModel(read_cameras(d / "cameras.txt"), read_images(d / "images.txt"),
                       read_points3d(d / "points3D.txt"))
