"""`dinovo synth ... --clip FIRST:COUNT`: a stretch of a longer route, identical to those frames of the full
rendering, numbered from 0, with its ground truth, per-frame files and world.json's frame order."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from dinovo_slam.synth import parse_clip, render_world


def test_a_clip_is_the_same_frames_of_the_full_route(tmp_path):
    full = render_world("city", tmp_path / "full", frames=12, seed=3, width=160, height=48)
    clip = render_world("city", tmp_path / "clip", frames=12, seed=3, width=160, height=48, clip=(5, 4))
    names = sorted(p.name for p in (clip / "image_2").glob("*.png"))
    assert names == [f"{k:06d}.png" for k in range(4)]
    for k in range(4):
        for cam in ("image_2", "image_0", "depth"):
            a = cv2.imread(str(full / cam / f"{5 + k:06d}.png"), cv2.IMREAD_UNCHANGED)
            b = cv2.imread(str(clip / cam / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert np.array_equal(a, b), (cam, k)
    gt_full = np.loadtxt(tmp_path / "full" / "poses" / "00.txt")
    gt_clip = np.loadtxt(tmp_path / "clip" / "poses" / "00.txt")
    assert np.allclose(gt_clip, gt_full[5:9])
    times = np.loadtxt(clip / "times.txt")
    assert times[0] == 0.0 and np.allclose(np.diff(times), np.diff(np.loadtxt(full / "times.txt"))[5:8])
    exposure_full = (tmp_path / "full" / "exposure.txt").read_text().splitlines()
    assert (tmp_path / "clip" / "exposure.txt").read_text().splitlines() == exposure_full[5:9]
    info = json.loads((tmp_path / "clip" / "world.json").read_text())
    assert info["clip"] == {"first": 5, "count": 4, "frame_order": [5, 6, 7, 8]} and info["frames"] == 12


@pytest.mark.parametrize("clip", [(10, 4), (-1, 3), (0, 1)])
def test_a_clip_outside_the_route_is_refused(tmp_path, clip):
    with pytest.raises(ValueError, match="does not fit"):
        render_world("city", tmp_path, frames=12, seed=3, width=160, height=48, clip=clip)


def test_parse_clip():
    assert parse_clip("125:60") == (125, 60)
    with pytest.raises(ValueError, match="FIRST:COUNT"):
        parse_clip("125")
