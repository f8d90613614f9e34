"""Training clips: short runs of frames with ground-truth poses and depth (TartanAir, synthetic worlds, ...).

Any sequence the readers open (`dinovo_slam.data.open_sequence`) can serve, provided every frame has a pose
and a depth map: TartanAir (`image_left`, `depth_left/*_depth.npy`, `pose_left.txt`) and the synthetic worlds
(KITTI layout with `depth/` PNGs and `poses/`). A clip is `clip_length` frames taken with a random stride, so
that the motion between frames varies as it does in real sequences.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..config import DataConfig
from ..data import open_sequence
from ..data.base import Sequence
from ..errors import DatasetError
from .augment import Augmentation

MAX_STRIDE = 2  # frames between clip members: 1 or 2 (doubling the motion now and then)


@dataclass
class Clip:
    """T frames of one sequence: images (T,3,H,W) float RGB 0..255, T_wc (T,4,4), depth (T,H,W) metres, K (4,)."""

    images: torch.Tensor
    poses_wc: torch.Tensor
    depths: torch.Tensor
    intrinsics: torch.Tensor
    source: str


def _check_training_sequence(seq: Sequence) -> None:
    """Fail before training starts if a sequence lacks the ground truth training needs."""
    gt = seq.ground_truth()
    if gt is None or len(gt[0]) < len(seq):
        have = 0 if gt is None else len(gt[0])
        raise DatasetError(f"{seq.path}: training needs a ground-truth pose for every frame "
                           f"({have} of {len(seq)} found)")
    first = seq[0]
    if first.depth is None:
        raise DatasetError(f"{seq.path}: training needs depth for every frame; frame 0 ({first.name}) has none "
                           "(TartanAir: depth_left/*_depth.npy; synthetic worlds: depth/*.png)")


class ClipDataset(torch.utils.data.Dataset):
    """Every start position of every sequence; item k is one clip (randomness from the given seed and k)."""

    def __init__(self, roots: list[str | Path], clip_length: int = 15, data_cfg: DataConfig | None = None,
                 augmentation: Augmentation | None = None, seed: int = 0) -> None:
        if not roots:
            raise DatasetError("no training data given (train.data: a list of sequence folders)")
        self.clip_length = clip_length
        self.augmentation = augmentation
        self.seed = seed
        self.sequences: list[Sequence] = []
        self.index: list[tuple[int, int]] = []  # (sequence, first frame)
        span = (clip_length - 1) * MAX_STRIDE + 1
        for root in roots:
            seq = open_sequence(Path(root), data_cfg or DataConfig())
            _check_training_sequence(seq)
            if len(seq) < clip_length:
                raise DatasetError(f"{root}: {len(seq)} frames, fewer than a clip of {clip_length}")
            s = len(self.sequences)
            self.sequences.append(seq)
            last_start = max(len(seq) - span, 0)
            self.index += [(s, i) for i in range(last_start + 1)]

    def __len__(self) -> int:
        return len(self.index)

    def frame_indices(self, k: int) -> list[int]:
        """The frames of clip k: a random stride of 1..MAX_STRIDE between members (consecutive if none fits)."""
        s, start = self.index[k]
        steps = np.random.default_rng([self.seed, k]).integers(1, MAX_STRIDE + 1, self.clip_length - 1)
        ids = start + np.concatenate([[0], np.cumsum(steps)])
        if ids[-1] >= len(self.sequences[s]):
            ids = start + np.arange(self.clip_length)
        return [int(i) for i in ids]

    def __getitem__(self, k: int) -> Clip:
        s, _ = self.index[k]
        seq = self.sequences[s]
        frames = [seq[i] for i in self.frame_indices(k)]
        for f in frames:
            if f.depth is None or f.pose_wc is None:
                what = "depth" if f.depth is None else "a ground-truth pose"
                raise DatasetError(f"{seq.path}: frame {f.index} ({f.name}) has no {what}")
        images = np.stack([f.image for f in frames])  # (T,H,W,3) uint8
        depths = np.stack([f.depth for f in frames]).astype(np.float32)
        poses = np.stack([f.pose_wc for f in frames])
        K = frames[0].intrinsics.as_array()
        if self.augmentation is not None:
            rng = np.random.default_rng([self.seed, k, 1])
            images, depths, poses, K = self.augmentation(images, depths, poses, K, rng)
        return Clip(images=torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float(),
                    poses_wc=torch.from_numpy(poses).float(), depths=torch.from_numpy(depths),
                    intrinsics=torch.from_numpy(np.asarray(K, np.float32)), source=f"{seq.path}:{frames[0].index}")
