"""The `Sequence` base class every reader derives from.

A reader lists its raw frames (names, timestamps) and calibration at construction time and reads
pixels only when a frame is requested. The base class applies `start/end/stride` to the raw list,
attaches ground truth (`data.gt` if given, else the dataset's own), builds the preprocessing once
(on the first image it sees, or from a size the reader knows) and turns raw images into `Frame`s.
"""
from __future__ import annotations

from collections.abc import Callable

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..config import DataConfig
from ..errors import DatasetError
from ..types import Frame, Intrinsics
from .calib import Calibration, load_calib
from .poses import GT_TOLERANCE_S, associate, read_trajectory
from .preprocess import Preprocessor

# (times or None for by-index, poses T_wc (N,4,4), source file for error messages)
GroundTruth = tuple[np.ndarray | None, np.ndarray, Path]


def select_indices(count: int, cfg: DataConfig, source: Path | str) -> np.ndarray:
    """Raw frame indices kept by start / end (exclusive) / stride; an empty selection is an error."""
    end = count if cfg.end is None else min(cfg.end, count)
    sel = np.arange(cfg.start, end, cfg.stride, dtype=np.int64)
    if count == 0:
        raise DatasetError(f"{source}: no frames found")
    if sel.size == 0:
        raise DatasetError(f"{source}: data.start={cfg.start}, data.end={cfg.end}, data.stride={cfg.stride} "
                           f"select no frame of the {count} available")
    return sel


class Sequence:
    """A dataset sequence: sized, indexable, lazily iterable collection of `Frame`s.

    `Frame.index` is the position in this (selected) sequence, 0..len-1; `raw_indices` maps it back
    to the dataset's own frame numbering. Subclasses implement `_read_raw` (and optionally
    `_read_depth`, `_dataset_gt`, `_iter_raw`) and call `_setup` from their constructor.
    """

    reader_name: str = ""
    looks_for: str = ""  # what auto-detection looks for, for error messages

    name: str

    def __init__(self, path: str | Path, cfg: DataConfig) -> None:
        self.path = Path(path)
        self.cfg = cfg
        self.name = self.path.name
        self._pre: Preprocessor | None = None
        self._probe: tuple[int, np.ndarray] | None = None

    # ---- hooks for readers -------------------------------------------------------------------
    @classmethod
    def detect(cls, path: Path) -> bool:
        """True when `path` looks like this reader's layout (used by `open_sequence` in auto mode)."""
        return False

    def _read_raw(self, k: int) -> np.ndarray:
        """Raw image of raw frame k (grey or RGB, uint8/uint16); DatasetError naming the file."""
        raise NotImplementedError

    def _read_depth(self, k: int) -> np.ndarray | None:
        """Raw-resolution depth (metres, 0 invalid) of raw frame k, if the source has one."""
        return None

    def _dataset_gt(self) -> GroundTruth | None:
        """The dataset's own ground truth; only called when `data.gt` is not given."""
        return None

    def _iter_raw(self) -> Iterator[tuple[int, np.ndarray]]:
        """(position, raw image) for each selected frame, in order. Override for sequential sources."""
        for i, k in enumerate(self._sel):
            yield i, self._take_raw(int(k))

    def _source(self, k: int) -> str:
        """What to name in an error about raw frame k (a file path by default)."""
        return str(self.path / self._raw_names[k])

    # ---- set-up ------------------------------------------------------------------------------
    def _setup(self, names: list[str], times: np.ndarray, calib: Calibration | None,
               size: tuple[int, int] | None = None) -> None:
        """Record the raw frame list, pick the calibration, select frames, attach ground truth."""
        self._raw_names = list(names)
        self._raw_times = np.asarray(times, np.float64)
        if len(self._raw_times) != len(self._raw_names):
            raise DatasetError(f"{self.path}: {len(self._raw_names)} frames but {len(self._raw_times)} timestamps")
        if self.cfg.calib:
            calib = load_calib(self.cfg.calib)
        if calib is None:
            raise DatasetError(f"{self.path}: no calibration found; give one with data.calib=FILE "
                               f"(text 'fx fy cx cy [k1 k2 p1 p2 [k3]]' or a YAML)")
        self.calibration = calib
        self._size_hint = size or calib.size
        self._sel = select_indices(len(self._raw_names), self.cfg, self.path)
        gt = (*read_trajectory(self.cfg.gt), Path(self.cfg.gt)) if self.cfg.gt else self._dataset_gt()
        self._attach_gt(gt)

    def _attach_gt(self, gt: GroundTruth | None) -> None:
        self._gt_times: np.ndarray | None = None
        self._gt_poses: np.ndarray | None = None
        self._gt_idx = np.full(len(self._sel), -1, np.int64)
        if gt is None:
            return
        times, poses, source = gt
        if times is None:  # one pose per raw frame (KITTI)
            if len(poses) < len(self._raw_names):
                raise DatasetError(f"ground truth {source} has {len(poses)} poses but the sequence has "
                                   f"{len(self._raw_names)} frames")
            self._gt_times = self._raw_times[self._sel]
            self._gt_poses = poses[self._sel]
            self._gt_idx = np.arange(len(self._sel))
            return
        t_sel = self._raw_times[self._sel]
        keep = (times >= t_sel.min() - GT_TOLERANCE_S) & (times <= t_sel.max() + GT_TOLERANCE_S)
        self._gt_times, self._gt_poses = times[keep], poses[keep]
        self._gt_idx = associate(t_sel, self._gt_times)

    # ---- public API --------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(len(self._sel))

    def __iter__(self) -> Iterator[Frame]:
        for i, raw in self._iter_raw():
            yield self._make_frame(i, raw)

    def frames(self, on_unreadable: Callable[[int, DatasetError], None] | None = None) -> Iterator[Frame]:
        """Iterate the frames; with `on_unreadable`, a frame that cannot be read is reported and skipped.

        Sources read strictly in order (video, bags) cannot skip: their errors end the iteration.
        """
        if on_unreadable is None or type(self)._iter_raw is not Sequence._iter_raw:
            yield from self
            return
        for i, k in enumerate(self._sel):
            try:
                frame = self._make_frame(i, self._take_raw(int(k)))
            except DatasetError as exc:
                on_unreadable(i, exc)
                continue
            yield frame

    def __getitem__(self, i: int) -> Frame:
        n = len(self)
        if not isinstance(i, (int, np.integer)):
            raise TypeError(f"sequence indices must be integers, not {type(i).__name__}")
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame {i} out of range for a sequence of {n} frames")
        return self._make_frame(int(i), self._take_raw(int(self._sel[i])))

    @property
    def timestamps(self) -> np.ndarray:
        """Seconds, one per selected frame."""
        return self._raw_times[self._sel].copy()

    @property
    def frame_names(self) -> list[str]:
        """Source file (or message) name of each selected frame."""
        return [self._raw_names[k] for k in self._sel]

    @property
    def raw_indices(self) -> np.ndarray:
        """The dataset's own index of each selected frame."""
        return self._sel.copy()

    @property
    def intrinsics(self) -> Intrinsics:
        """Intrinsics of the delivered (undistorted, resized, cropped) images."""
        return self.preprocessor.intrinsics

    @property
    def preprocessor(self) -> Preprocessor:
        """The sequence's preprocessing; built on first use (may read the first image for its size)."""
        if self._pre is None:
            size = self._size_hint
            if size is None:
                k = int(self._sel[0])
                raw = self._read_raw(k)
                self._probe = (k, raw)
                size = (raw.shape[1], raw.shape[0])
            self._pre = Preprocessor(self.calibration, size, self.cfg.resize, self.cfg.multiple)
        return self._pre

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(timestamps (N,), T_wc (N,4,4)) of the ground truth over the selected frames' time span, or None."""
        if self._gt_times is None or self._gt_poses is None:
            return None
        return self._gt_times.copy(), self._gt_poses.copy()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, frames={len(self)}, path={str(self.path)!r})"

    # ---- internals ---------------------------------------------------------------------------
    def _take_raw(self, k: int) -> np.ndarray:
        if self._probe is not None and self._probe[0] == k:
            raw, self._probe = self._probe[1], None
            return raw
        return self._read_raw(k)

    def _make_frame(self, i: int, raw: np.ndarray) -> Frame:
        k = int(self._sel[i])
        if self._pre is None and self._size_hint is None:
            self._size_hint = (raw.shape[1], raw.shape[0])
        pre = self.preprocessor
        if (raw.shape[1], raw.shape[0]) != pre.raw_size:
            raise DatasetError(f"{self._source(k)}: image is {raw.shape[1]}x{raw.shape[0]}, expected "
                               f"{pre.raw_size[0]}x{pre.raw_size[1]} like the rest of the sequence / its calibration")
        depth = self._read_depth(k)
        if depth is not None:
            if depth.shape[:2] != raw.shape[:2]:
                raise DatasetError(f"depth of {self._source(k)} is {depth.shape[1]}x{depth.shape[0]}, "
                                   f"image is {raw.shape[1]}x{raw.shape[0]}")
            depth = pre.depth(depth)
        return Frame(index=i, timestamp=float(self._raw_times[k]), image=pre.image(raw),
                     intrinsics=pre.intrinsics, pose_wc=self._pose_of(i), depth=depth, name=self._raw_names[k])

    def _pose_of(self, i: int) -> np.ndarray | None:
        g = int(self._gt_idx[i])
        return self._gt_poses[g].copy() if g >= 0 and self._gt_poses is not None else None
