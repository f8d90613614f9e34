"""Preprocessing: intrinsics after resize + crop re-project exactly; undistortion puts points where they belong."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dinovo_slam.config import DataConfig
from dinovo_slam.data import Calibration, Preprocessor, open_sequence
from dinovo_slam.types import Intrinsics

K0 = Intrinsics(500.0, 480.0, 319.2, 241.7)
W, H = 640, 480
X = np.array([0.31, -0.17, 2.4])  # a 3-D point in the camera frame


def project(K: Intrinsics, p: np.ndarray) -> np.ndarray:
    return np.array([K.fx * p[0] / p[2] + K.cx, K.fy * p[1] / p[2] + K.cy])


def blob(shape: tuple[int, int], centres: np.ndarray, sigma: float) -> np.ndarray:
    """uint8 image with Gaussian dots (peak 250) centred at sub-pixel positions."""
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
    img = np.zeros(shape)
    for u, v in np.atleast_2d(centres):
        img += 250.0 * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma ** 2))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def centroid(img: np.ndarray, near: np.ndarray, r: int) -> np.ndarray:
    g = img[..., 0].astype(np.float64) if img.ndim == 3 else img.astype(np.float64)
    u0, v0 = int(round(near[0])), int(round(near[1]))
    win = g[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1]
    yy, xx = np.mgrid[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1]
    return np.array([(win * xx).sum() / win.sum(), (win * yy).sum() / win.sum()])


@pytest.mark.parametrize("resize,multiple", [(1.0, 8), (0.5, 64), (0.37, 16), (1.3, 24)])
def test_resize_crop_intrinsics_reproject(resize: float, multiple: int) -> None:
    pre = Preprocessor(Calibration(K0), (W, H), resize, multiple)
    rw, rh = round(W * resize), round(H * resize)
    cw, ch = rw // multiple * multiple, rh // multiple * multiple
    assert pre.size == (cw, ch)
    left, top = (rw - cw) // 2, (rh - ch) // 2
    # the transform applied to the pixel, written out independently (pixel-centre convention)
    u, v = project(K0, X)
    expected = np.array([(u + 0.5) * rw / W - 0.5 - left, (v + 0.5) * rh / H - 0.5 - top])
    np.testing.assert_allclose(project(pre.intrinsics, X), expected, atol=1e-6)
    np.testing.assert_allclose(pre.point([u, v]), expected, atol=1e-9)

    # the pixel content moved there too: a dot drawn at the projection lands at the new projection
    img = pre.image(blob((H, W), np.array([u, v]), sigma=4.0))
    assert img.shape == (ch, cw, 3) and img.dtype == np.uint8
    np.testing.assert_allclose(centroid(img, expected, r=int(np.ceil(14 * resize))), expected, atol=0.15)


def test_resize_crop_through_a_sequence(tmp_path: Path) -> None:
    """Same check through the folder reader: Sequence.intrinsics and the delivered image agree."""
    u, v = project(K0, X)
    for i in range(2):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), blob((H, W), np.array([u, v]), 4.0))
    (tmp_path / "calib.txt").write_text(f"{K0.fx} {K0.fy} {K0.cx} {K0.cy}\n")
    seq = open_sequence(tmp_path, DataConfig(resize=0.5, multiple=32))
    assert seq.reader_name == "folder" and len(seq) == 2
    f = seq[1]
    assert f.image.shape == (224, 320, 3) and f.intrinsics == seq.intrinsics
    expected = project(seq.intrinsics, X)
    np.testing.assert_allclose(expected, [(u + 0.5) * 0.5 - 0.5, (v + 0.5) * 0.5 - 0.5 - 8], atol=1e-6)
    np.testing.assert_allclose(centroid(f.image, expected, r=7), expected, atol=0.15)


def distort(K: Intrinsics, d: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Radial-tangential (k1 k2 p1 p2 [k3]) model applied to ideal pixels (N,2)."""
    k1, k2, p1, p2 = d[:4]
    k3 = d[4] if len(d) > 4 else 0.0
    x = (uv[:, 0] - K.cx) / K.fx
    y = (uv[:, 1] - K.cy) / K.fy
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([K.fx * xd + K.cx, K.fy * yd + K.cy], axis=1)


@pytest.mark.parametrize("dist", [
    np.array([-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]),  # EuRoC cam0 (4 coefficients)
    np.array([0.2624, -0.9531, -0.0054, 0.0026, 1.1633]),  # TUM fr1 (5 coefficients)
])
def test_undistortion_moves_points_to_ideal_projection(dist: np.ndarray) -> None:
    K = Intrinsics(458.654, 457.296, 367.215, 248.375) if len(dist) == 4 else Intrinsics(517.3, 516.5, 318.6, 255.3)
    w, h = (752, 480) if len(dist) == 4 else (640, 480)
    ideal = np.array([[0.5 * w, 0.5 * h], [0.2 * w, 0.25 * h], [0.8 * w, 0.3 * h], [0.25 * w, 0.75 * h],
                      [0.75 * w, 0.8 * h]])
    distorted = distort(K, dist, ideal)
    # the model agrees with OpenCV's (guards the test's own formula)
    rays = np.column_stack([(ideal[:, 0] - K.cx) / K.fx, (ideal[:, 1] - K.cy) / K.fy, np.ones(len(ideal))])
    cv_pts, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K.matrix(), dist)
    np.testing.assert_allclose(cv_pts[:, 0], distorted, atol=1e-6)

    pre = Preprocessor(Calibration(K, dist), (w, h), 1.0, 1)
    assert pre.intrinsics == K  # same K kept for the output
    out = pre.image(blob((h, w), distorted, sigma=2.0))
    moved = np.linalg.norm(distorted - ideal, axis=1)
    assert moved.max() > 5.0  # the test means something: the distortion is several pixels here
    for p in ideal:
        assert np.linalg.norm(centroid(out, p, r=7) - p) < 0.5


def test_grey_uint16_and_rgb_inputs() -> None:
    pre = Preprocessor(Calibration(Intrinsics(10, 10, 3.5, 2.5)), (8, 6), 1.0, 4)
    grey16 = np.full((6, 8), 65535, np.uint16)
    out = pre.image(grey16)
    assert out.shape == (4, 8, 3) and out.dtype == np.uint8 and (out == 255).all()
    rgb = np.zeros((6, 8, 3), np.uint8)
    rgb[..., 0] = 200
    out = pre.image(rgb)
    assert (out[..., 0] == 200).all() and (out[..., 1:] == 0).all()
    depth = np.arange(48, dtype=np.float32).reshape(6, 8)
    np.testing.assert_array_equal(pre.depth(depth), depth[1:5])
