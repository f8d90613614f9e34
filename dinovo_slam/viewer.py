"""Live view: a do-nothing `NullViewer` when off (the pipeline calls it unconditionally and never branches),
and a `RerunViewer` (the optional `rerun-sdk` extra, imported only when the viewer is switched on) that logs
the image with its selected patches coloured by weight, the trajectory and the map.
"""
from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Protocol

import numpy as np

from .errors import DinovoError
from .types import Frame, FramePatches

log = logging.getLogger("dinovo_slam.viewer")

INSTALL_HINT = "pip install 'dinovo-slam[viewer]'  (or: pip install rerun-sdk==0.41.0)"
MAP_EVERY = 10  # the map is re-sent every this many frames (it is the heavy part)
PATCH_RADIUS_PX = 3.0


class ViewerError(DinovoError):
    """The live viewer cannot start (rerun missing)."""


class Viewer(Protocol):
    def on_frame(self, frame: Frame, frontend: object, backend: object | None) -> None:
        """Called after each frame is tracked; a viewer pulls what it shows from the frontend/backend."""
        ...

    def close(self) -> None: ...


class NullViewer:
    """The viewer when `output.viewer` is off: every call returns at once (nothing is computed for it)."""

    def on_frame(self, frame: Frame, frontend: object, backend: object | None) -> None:
        return None

    def close(self) -> None:
        return None


def weight_colours(weight: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: low weight red, high weight green (clipped to [0, 1])."""
    w = np.clip(np.asarray(weight, np.float64), 0.0, 1.0)[:, None]
    return np.round(np.array([230.0, 40.0, 40.0]) * (1 - w) + np.array([40.0, 220.0, 60.0]) * w).astype(np.uint8)


def frame_patches(frontend: object, frame_id: int) -> FramePatches | None:
    """The patches of `frame_id`, by the Frontend protocol's `frame_patches` (frontend/protocol.py)."""
    return frontend.frame_patches(frame_id)  # type: ignore[attr-defined]


class RerunViewer:
    """Streams to a rerun viewer (spawned, or `connect` to a running one, or `save` to an .rrd file)."""

    def __init__(self, app_id: str = "dinovo-slam", spawn: bool = True, save: str | None = None,
                 recording=None) -> None:
        try:
            import rerun as rr
        except ImportError as exc:
            raise ViewerError(f"the live viewer needs rerun, which is not installed: {INSTALL_HINT}") from exc
        self.rr = rr
        if recording is not None:  # tests and embedding: an existing (e.g. memory) recording
            self.rec = recording
        else:
            self.rec = rr.RecordingStream(app_id)
            if save:
                self.rec.save(save)
            elif spawn:
                self.rec.spawn()
        self.frames = 0
        self._path: dict[int, np.ndarray] = {}
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)  # x right, y down, z forward

    def on_frame(self, frame: Frame, frontend: object, backend: object | None) -> None:
        # keyframe poses as last seen in the window (the whole trajectory each frame would cost O(frames))
        self._path.update(frontend.window_poses_wc())
        self.log_frame(frame, frame_patches(frontend, frame.index), self._path)
        if backend is not None and self.frames % MAP_EVERY == 0:
            est = backend.estimate()
            self.log_map(est.points_w, est.point_rgb)

    def log_frame(self, frame: Frame, patches: FramePatches | None, poses_wc: Mapping[int, np.ndarray]) -> None:
        rr = self.rr
        self.rec.set_time("frame", sequence=frame.index)
        self.rec.log("camera/image", rr.Image(frame.image))
        if patches is not None and len(patches.xy):
            self.rec.log("camera/image/patches", rr.Points2D(patches.xy, colors=weight_colours(patches.weight),
                                                             radii=PATCH_RADIUS_PX))
        if poses_wc:
            ids = sorted(poses_wc)
            centres = np.array([poses_wc[f][:3, 3] for f in ids])
            self.rec.log("world/trajectory", rr.LineStrips3D([centres]))
            T = poses_wc[ids[-1]]
            fx, fy, cx, cy = frame.intrinsics.as_array()
            h, w = frame.image.shape[:2]
            self.rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            self.rec.log("world/camera", rr.Pinhole(focal_length=[fx, fy], principal_point=[cx, cy],
                                                    width=w, height=h))
        self.frames += 1

    def log_map(self, points_w: np.ndarray, rgb: np.ndarray) -> None:
        ok = np.isfinite(points_w).all(axis=1)
        if ok.any():
            self.rec.log("world/map", self.rr.Points3D(points_w[ok], colors=rgb[ok]))

    def close(self) -> None:
        try:
            self.rec.flush()
        except Exception:  # noqa: BLE001 - a closed viewer window must not fail the run
            log.debug("rerun flush failed", exc_info=True)


def build_viewer(enabled: bool, **kwargs) -> NullViewer | RerunViewer:
    """A RerunViewer when enabled, else the do-nothing viewer."""
    return RerunViewer(**kwargs) if enabled else NullViewer()
