"""Readers on the real shared subsets (KITTI 06 frames 0-50, EuRoC V1_01_easy head); skipped when absent."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dinovo_slam.config import DataConfig
from dinovo_slam.data import open_sequence
from dinovo_slam.data.euroc import EurocSequence
from dinovo_slam.data.kitti import KittiSequence

DATASETS = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"
KITTI = DATASETS / "kitti_odometry_subset"
EUROC = DATASETS / "euroc_V1_01_easy_head"


@pytest.fixture
def kitti_root() -> Path:
    if not (KITTI / "sequences" / "06").is_dir():
        pytest.skip(f"shared KITTI subset not found at {KITTI}")
    return KITTI


@pytest.fixture
def euroc_root() -> Path:
    if not (EUROC / "mav0").is_dir():
        pytest.skip(f"shared EuRoC clip not found at {EUROC}")
    return EUROC


def test_kitti_subset(kitti_root: Path) -> None:
    seq = open_sequence(kitti_root, DataConfig())  # root holding sequences/ with one sequence
    assert isinstance(seq, KittiSequence)
    assert seq.name == "06" and len(seq) == 51
    # 1226x370 cropped (centred) to multiples of 8: 1224x368, one pixel off each side
    P0 = np.array(open(kitti_root / "sequences/06/calib.txt").readline().split()[1:], float).reshape(3, 4)
    K = seq.intrinsics
    assert (K.fx, K.fy) == (P0[0, 0], P0[1, 1])
    assert K.cx == pytest.approx(P0[0, 2] - 1) and K.cy == pytest.approx(P0[1, 2] - 1)
    times = np.loadtxt(kitti_root / "sequences/06/times.txt")
    np.testing.assert_allclose(seq.timestamps, times)

    gt_t, gt_T = seq.ground_truth()
    assert gt_T.shape == (51, 4, 4) and gt_t.shape == (51,)
    np.testing.assert_allclose(gt_T[0], np.eye(4), atol=1e-9)
    official = np.loadtxt(kitti_root / "poses/06.txt").reshape(-1, 3, 4)
    np.testing.assert_allclose(gt_T[:, :3, :], official)

    f = seq[50]
    assert f.image.shape == (368, 1224, 3) and f.image.dtype == np.uint8
    raw = cv2.imread(str(kitti_root / "sequences/06/image_0/000050.png"), cv2.IMREAD_GRAYSCALE)
    assert raw.shape == (370, 1226)
    np.testing.assert_array_equal(f.image[:, :, 0], raw[1:369, 1:1225])
    np.testing.assert_array_equal(f.image[:, :, 0], f.image[:, :, 2])
    np.testing.assert_allclose(f.pose_wc[:3, :], official[50])
    assert f.timestamp == pytest.approx(times[50]) and f.name == "000050.png" and f.depth is None


def test_kitti_subset_sequence_folder_and_selection(kitti_root: Path) -> None:
    seq = open_sequence(kitti_root / "sequences" / "06", DataConfig(start=10, end=20, stride=3))
    assert len(seq) == 4 and seq.raw_indices.tolist() == [10, 13, 16, 19]
    assert seq.frame_names == ["000010.png", "000013.png", "000016.png", "000019.png"]
    official = np.loadtxt(kitti_root / "poses/06.txt").reshape(-1, 3, 4)
    frames = list(seq)
    assert [fr.index for fr in frames] == [0, 1, 2, 3]
    np.testing.assert_allclose(frames[2].pose_wc[:3, :], official[16])
    assert seq.ground_truth()[1].shape == (4, 4, 4)


def test_euroc_clip(euroc_root: Path) -> None:
    for path in (euroc_root, euroc_root / "mav0"):
        seq = open_sequence(path, DataConfig())
        assert isinstance(seq, EurocSequence) and len(seq) == 95
    assert seq.name == "euroc_V1_01_easy_head"
    assert seq.timestamps[0] == pytest.approx(1403715273.262142976, abs=1e-6)
    np.testing.assert_allclose(np.diff(seq.timestamps), 0.05, atol=1e-4)
    K = seq.intrinsics  # 752x480 is already a multiple of 8; undistortion keeps K
    assert (K.fx, K.fy, K.cx, K.cy) == (458.654, 457.296, 367.215, 248.375)
    np.testing.assert_allclose(seq.calibration.distortion, [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])

    frames = list(seq)
    have = [f.index for f in frames if f.pose_wc is not None]
    assert have == list(range(21, 95))
    gt_t, gt_T = seq.ground_truth()
    assert len(gt_t) == 74 and gt_T.shape == (74, 4, 4)
    assert gt_t[0] == pytest.approx(seq.timestamps[21], abs=1e-6)
    # first GT row: p = (0.8687, 2.2070, 0.9258), q (w x y z) = (0.42596, 0.62620, -0.54414, 0.36103)
    np.testing.assert_allclose(frames[21].pose_wc[:3, 3], [0.8687393558, 2.2070275302, 0.9257726725])
    w, x, y, z = 0.4259596512, 0.6262011737, -0.5441421096, 0.361026079545
    assert frames[21].pose_wc[0, 0] == pytest.approx(1 - 2 * (y * y + z * z), abs=1e-6)

    # undistortion applied: equals OpenCV's undistort with the same K, and differs from the raw image
    raw = cv2.imread(str(euroc_root / "mav0/cam0/data" / seq.frame_names[0]), cv2.IMREAD_GRAYSCALE)
    ref = cv2.undistort(raw, K.matrix(), seq.calibration.distortion)
    img = frames[0].image[:, :, 0].astype(int)
    inner = (slice(40, -40), slice(40, -40))
    assert np.abs(img[inner] - ref[inner]).mean() < 1.0
    assert np.abs(img[inner] - raw[inner].astype(int)).mean() > 5.0
