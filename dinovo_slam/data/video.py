"""Video files (cv2.VideoCapture) and live cameras (`0`, `/dev/video0`); calibration from `data.calib`.

Video files: frame count, fps and size from the container (no frame decoded at construction);
timestamps = frame index / container fps (`data.fps` when the container has none), so variable
frame-rate videos get nominal times. Iteration decodes sequentially; `seq[i]` seeks with
CAP_PROP_POS_FRAMES. Live cameras: iteration only (no random access), timestamps from the wall
clock since the first frame, `len()` only when `data.end` bounds the stream.
"""
from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from ..config import DataConfig
from ..errors import DatasetError
from ..types import Frame
from .base import Sequence
from .preprocess import Preprocessor
from .calib import Calibration, load_calib
from .registry import register_reader

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv", ".ts",
                    ".mjpeg", ".h264", ".h265")
_DEVICE = re.compile(r"^(?:/dev/video)?(\d+)$")


def camera_index(path: str | Path) -> int | None:
    """Device number of `0` / `/dev/video0`, else None (an existing file or folder is never a camera)."""
    text = str(path)
    m = _DEVICE.match(text)
    if m is None or (Path(text).exists() and not text.startswith("/dev/")):
        return None
    return int(m.group(1))


def _require_calib(cfg: DataConfig, source: str) -> Calibration:
    if not cfg.calib:
        raise DatasetError(f"{source}: a video or camera has no calibration of its own; give data.calib=FILE "
                           f"(text 'fx fy cx cy [k1 k2 p1 p2 [k3]]' or a YAML)")
    return load_calib(cfg.calib)


def _rgb(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 and img.shape[2] == 3 else img


@register_reader("video")
class VideoSequence(Sequence):
    """A video file; constructing it with a device path gives a `CameraSequence`."""

    looks_for = f"video: a file ending in {', '.join(VIDEO_EXTENSIONS[:6])}..., or a camera index 0 / /dev/video0"
    live = False

    def __new__(cls, path: str | Path, cfg: DataConfig) -> "VideoSequence":
        if cls is VideoSequence and camera_index(path) is not None:
            return super().__new__(CameraSequence)
        return super().__new__(cls)

    @classmethod
    def detect(cls, path: Path) -> bool:
        return (path.is_file() and path.suffix.lower() in VIDEO_EXTENSIONS) or camera_index(path) is not None

    def __init__(self, path: str | Path, cfg: DataConfig) -> None:
        path = Path(path)
        if not path.is_file():
            raise DatasetError(f"video file not found: {path}")
        super().__init__(path, cfg)
        self.name = path.stem
        calib = _require_calib(cfg, str(path))
        cap = self._open()
        try:
            count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            fps = float(cap.get(cv2.CAP_PROP_FPS))
            size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
            if count <= 0:  # container without a frame count: count by grabbing (no retrieve)
                count = 0
                while cap.grab():
                    count += 1
        finally:
            cap.release()
        self.fps = fps if fps > 0 and np.isfinite(fps) else cfg.fps
        names = [f"{path.name}#{k:06d}" for k in range(count)]
        self._setup(names, np.arange(count, dtype=np.float64) / self.fps, calib,
                    size if size[0] > 0 and size[1] > 0 else None)
        self._cap: cv2.VideoCapture | None = None

    def _open(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise DatasetError(f"cannot open video {self.path} (unsupported container or codec?)")
        return cap

    def _source(self, k: int) -> str:
        return f"{self.path} frame {k}"

    def _read_raw(self, k: int) -> np.ndarray:
        if self._cap is None:
            self._cap = self._open()
        self._cap.set(cv2.CAP_PROP_POS_FRAMES, k)
        ok, img = self._cap.read()
        if not ok or img is None:
            raise DatasetError(f"cannot read frame {k} of video {self.path}")
        return _rgb(img)

    def _iter_raw(self) -> Iterator[tuple[int, np.ndarray]]:
        self._probe = None
        cap = self._open()
        try:
            pos = 0
            for i, k in enumerate(self._sel):
                while pos < k:
                    if not cap.grab():
                        raise DatasetError(f"video {self.path} ended at frame {pos}, expected {len(self._raw_names)}")
                    pos += 1
                ok, img = cap.read()
                pos += 1
                if not ok or img is None:
                    raise DatasetError(f"cannot read frame {k} of video {self.path} "
                                       f"(container claims {len(self._raw_names)} frames)")
                yield i, _rgb(img)
        finally:
            cap.release()

    def __del__(self) -> None:
        cap = getattr(self, "_cap", None)
        if cap is not None:
            cap.release()


class CameraSequence(VideoSequence):
    """A live camera: iterate only; `len()` needs `data.end`."""

    live = True

    def __init__(self, path: str | Path, cfg: DataConfig) -> None:
        Sequence.__init__(self, Path(str(path)), cfg)
        index = camera_index(path)
        assert index is not None
        self.device = index
        self.name = f"camera{index}"
        self.calibration = _require_calib(cfg, f"camera {path}")
        self._size_hint = self.calibration.size
        self._raw_names: list[str] = []
        self._raw_times: list[float] = []  # type: ignore[assignment]
        self._sel: list[int] = []  # type: ignore[assignment]
        self._gt_times = self._gt_poses = None
        self._cap = None

    def __len__(self) -> int:
        if self.cfg.end is None:
            raise TypeError("a live camera has no length; set data.end to bound the stream")
        return len(range(self.cfg.start, self.cfg.end, self.cfg.stride))

    def __getitem__(self, i: int) -> Frame:
        raise DatasetError(f"camera {self.path}: random access is not possible on a live camera; iterate instead")

    @property
    def timestamps(self) -> np.ndarray:
        """Wall-clock times (s since the first frame) of the frames delivered so far."""
        return np.asarray([self._raw_times[k] for k in self._sel], np.float64)

    @property
    def raw_indices(self) -> np.ndarray:
        return np.asarray(self._sel, np.int64)

    @property
    def preprocessor(self) -> Preprocessor:
        if self._pre is None and self._size_hint is None:
            raise DatasetError(f"camera {self.path}: image size unknown until the first frame is read")
        return super().preprocessor

    def _pose_of(self, i: int) -> np.ndarray | None:
        return None

    def _iter_raw(self) -> Iterator[tuple[int, np.ndarray]]:
        cap = cv2.VideoCapture(self.device)
        if not cap.isOpened():
            raise DatasetError(f"cannot open camera {self.path}")
        try:
            start, end, stride = self.cfg.start, self.cfg.end, self.cfg.stride
            k, t0 = 0, None
            while end is None or k < end:
                ok, img = cap.read()
                if not ok or img is None:
                    return
                now = time.monotonic()
                t0 = now if t0 is None else t0
                self._raw_names.append(f"camera{self.device}#{k:06d}")
                self._raw_times.append(now - t0)
                if k >= start and (k - start) % stride == 0:
                    self._sel.append(k)
                    yield len(self._sel) - 1, _rgb(img)
                k += 1
        finally:
            cap.release()


__all__ = ["VideoSequence", "CameraSequence", "camera_index"]
