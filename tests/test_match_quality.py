"""The matching-feature hit rate (train/match_quality.py) on a synthetic clip with known correspondences."""
from __future__ import annotations

import torch

from dinovo_slam.config import load_config
from dinovo_slam.train.ladder import SMALLEST, smallest_clip
from dinovo_slam.train.match_quality import chance_rate, hit_rates, image_patch_features

RADIUS = 4  # the smallest clip's 40x16 map leaves few points inside a wider window


def test_image_patches_find_true_matches_and_noise_does_not(tmp_path):
    cfg = load_config("train_cpu", [*SMALLEST, "runtime.threads=1"])
    clip = smallest_clip(cfg, tmp_path)
    chance = chance_rate(RADIUS)
    image = hit_rates(image_patch_features, [clip], gaps=(1, 2), radius=RADIUS)
    g = torch.Generator().manual_seed(0)
    noise = hit_rates(lambda im: torch.randn(im.shape[0], 16, im.shape[2] // 4, im.shape[3] // 4, generator=g),
                      [clip], gaps=(1, 2), radius=RADIUS)
    # the trivial baseline is chance (9 of 81 window pixels); random features stay near it, while the true
    # correspondence makes the image's own patches hit several times as often
    for gap in (1, 2):
        assert noise[gap] < 2 * chance
        assert image[gap] > 2.5 * chance and image[gap] > 2 * noise[gap]
