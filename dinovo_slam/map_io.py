"""Map files: a coloured PLY written with numpy alone (binary little-endian), and `map.npz`, the run
folder's record of the backend's final map (keyframe poses, intrinsics, points, colours, observations)
from which `dinovo export` builds point clouds and COLMAP models.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DinovoError
from .types import Estimate, FactorBatch, Intrinsics

MAP_FILE = "map.npz"
MAP_FORMAT_VERSION = 1


class MapFileError(DinovoError):
    """A map file is missing, truncated or of an unknown format."""


def write_ply(path: Path, points: np.ndarray, rgb: np.ndarray | None = None) -> Path:
    """Write (N,3) points with optional (N,3) uint8 colours; non-finite points are dropped."""
    points = np.asarray(points, dtype=np.float64)
    keep = np.isfinite(points).all(axis=1)
    points = points[keep]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if rgb is not None:
        rgb = np.asarray(rgb, dtype=np.uint8)[keep]
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(points.shape[0], dtype=fields)
    data["x"], data["y"], data["z"] = points[:, 0], points[:, 1], points[:, 2]
    if rgb is not None:
        data["red"], data["green"], data["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {points.shape[0]}",
              "property float x", "property float y", "property float z"]
    if rgb is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    tmp = Path(str(path) + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(data.tobytes())
    tmp.replace(path)
    return Path(path)


@dataclass
class MapData:
    """The final map of a run. Observation m sees point `obs_point[m]` in keyframe `obs_frame[m]` at
    pixel `obs_xy[m]` (the host observation included); only points and frames of the estimate appear."""

    frame_ids: np.ndarray  # (K,) int64
    poses_wc: np.ndarray  # (K, 4, 4)
    intrinsics: np.ndarray  # (4,) fx fy cx cy
    image_size: np.ndarray  # (2,) width height
    point_ids: np.ndarray  # (P,) int64
    points_w: np.ndarray  # (P, 3)
    colors: np.ndarray  # (P, 3) uint8
    obs_point: np.ndarray  # (M,) int64
    obs_frame: np.ndarray  # (M,) int64
    obs_xy: np.ndarray  # (M, 2) float32

    @property
    def num_points(self) -> int:
        return int(self.point_ids.shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.frame_ids.shape[0])


class ObservationLog:
    """The run's one store of which patch was observed where (the backend keeps no such list): the loop
    detectors read a frame's observations and a keyframe's own patches from it, and map.npz is built from it.

    Filled batch by batch by the map service. Edges below `min_weight` are left out, as the backend leaves
    them out of its graph; each new patch counts as observed at its host pixel. Per frame, a list of
    (patch ids, pixels) chunks, int64 / float32 (a full KITTI sequence has millions of edges).
    """

    def __init__(self, min_weight: float = 0.0) -> None:
        self.min_weight = float(min_weight)
        self._by_frame: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._hosted: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # host frame -> its patches, host pixels

    def add(self, batch: FactorBatch) -> None:
        if batch.num_edges:
            keep = batch.weight.min(axis=1) >= self.min_weight
            for f in np.unique(batch.target_frame[keep]).tolist():
                m = keep & (batch.target_frame == f)
                self._append(int(f), batch.patch_ids[m], batch.target_xy[m])
        for h in np.unique(batch.new_patch_host).tolist():
            m = batch.new_patch_host == h
            self._append(int(h), batch.new_patch_ids[m], batch.new_patch_xy[m])
            # at full precision: proximity measures flow from these pixels
            self._hosted[int(h)] = (np.asarray(batch.new_patch_ids[m], np.int64), np.asarray(batch.new_patch_xy[m]))

    def _append(self, frame: int, point: np.ndarray, xy: np.ndarray) -> None:
        if point.size:
            self._by_frame.setdefault(frame, []).append((np.asarray(point, np.int64),
                                                         np.asarray(xy, np.float32).reshape(-1, 2)))

    def in_frame(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """The patches observed in `frame` and where (ids (M,), pixels (M, 2)); empty if none."""
        chunks = self._by_frame.get(int(frame))
        if not chunks:
            return np.zeros(0, np.int64), np.zeros((0, 2), np.float32)
        return np.concatenate([c[0] for c in chunks]), np.concatenate([c[1] for c in chunks])

    def hosted_by(self, frame: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The patches keyframe `frame` introduced (ids, host pixels), once its batch has been added."""
        return self._hosted.get(int(frame))

    def host_frames(self, start: int = 0) -> list[int]:
        """The keyframes whose own patches have been added, in the order they were, from the `start`-th on."""
        return list(itertools.islice(self._hosted, start, None))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every observation as (point, frame, pixel) arrays, one per (point, frame)."""
        if not self._by_frame:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2), np.float32)
        point = np.concatenate([c[0] for cs in self._by_frame.values() for c in cs])
        frame = np.concatenate([np.full(c[0].size, f, np.int64) for f, cs in self._by_frame.items() for c in cs])
        xy = np.concatenate([c[1] for cs in self._by_frame.values() for c in cs])
        # one observation per (point, frame): a host edge and the host observation coincide
        _, first = np.unique(np.stack([point, frame], axis=1), axis=0, return_index=True)
        first = np.sort(first)
        return point[first], frame[first], xy[first]


def merge_estimates(estimates: list[Estimate]) -> Estimate:
    """One estimate from the disjoint map segments of a run (frames and patch ids never repeat)."""
    poses: dict[int, np.ndarray] = {}
    for e in estimates:
        poses.update(e.poses_wc)
    return Estimate(poses, np.concatenate([e.points_w.reshape(-1, 3) for e in estimates]),
                    np.concatenate([np.asarray(e.point_ids, np.int64) for e in estimates]),
                    np.concatenate([np.asarray(e.point_rgb, np.uint8).reshape(-1, 3) for e in estimates]))


def build_map(est: Estimate, intrinsics: Intrinsics, image_size: tuple[int, int],
              observations: tuple[np.ndarray, np.ndarray, np.ndarray]) -> MapData:
    """The map of a backend estimate; `observations` (point, frame, pixel: `ObservationLog.arrays`) of points
    or frames it does not hold are dropped."""
    frame_ids = np.array(sorted(est.poses_wc), dtype=np.int64)
    poses = np.stack([est.poses_wc[int(f)] for f in frame_ids]) if frame_ids.size else np.zeros((0, 4, 4))
    finite = np.isfinite(est.points_w).all(axis=1)
    point_ids = np.asarray(est.point_ids, np.int64)[finite]
    obs_point, obs_frame, obs_xy = observations
    keep = np.isin(obs_point, point_ids) & np.isin(obs_frame, frame_ids)
    return MapData(frame_ids, poses, intrinsics.as_array(), np.asarray(image_size, np.int64), point_ids,
                   np.asarray(est.points_w, np.float64)[finite], np.asarray(est.point_rgb, np.uint8)[finite],
                   obs_point[keep], obs_frame[keep], obs_xy[keep])


def save_map(path: Path, m: MapData) -> Path:
    """Write `map.npz` atomically (temp file + rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, version=np.int64(MAP_FORMAT_VERSION), frame_ids=m.frame_ids, poses_wc=m.poses_wc,
                        intrinsics=m.intrinsics, image_size=m.image_size, point_ids=m.point_ids,
                        points_w=m.points_w, colors=m.colors, obs_point=m.obs_point, obs_frame=m.obs_frame,
                        obs_xy=m.obs_xy)
    tmp.replace(path)
    return path


def load_map(path: Path) -> MapData:
    path = Path(path)
    if path.is_dir():
        path = path / MAP_FILE
    if not path.is_file():
        raise MapFileError(f"map file not found: {path} (runs write it when output.save_map is true and the "
                           "backend is enabled)")
    try:
        with np.load(path) as z:
            version = int(z["version"])
            if version != MAP_FORMAT_VERSION:
                raise MapFileError(f"{path}: map format version {version}, this version reads "
                                   f"{MAP_FORMAT_VERSION}")
            return MapData(**{k: z[k] for k in MapData.__dataclass_fields__})
    except (OSError, ValueError, KeyError) as exc:
        raise MapFileError(f"{path}: not a readable map file ({exc})") from exc
