"""Umeyama Sim(3) and its RANSAC on synthetic 3-D points with a known Sim(3) (and outliers)."""
from __future__ import annotations

import numpy as np
import pytest

from dinovo_slam.loop.sim3 import Sim3, ransac_umeyama, umeyama


def rotation(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


TRUE = Sim3(1.7, rotation([0.3, -1.0, 0.4], 0.6), np.array([2.0, -1.0, 5.0]))


def points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-5, -3, 4], [5, 3, 30], size=(n, 3))  # a camera's view: in front, spread in depth


def test_umeyama_recovers_exact_similarity() -> None:
    src = points(20)
    est = umeyama(src, TRUE.apply(src))
    assert est.scale == pytest.approx(TRUE.scale, rel=1e-9)
    np.testing.assert_allclose(est.rotation, TRUE.rotation, atol=1e-9)
    np.testing.assert_allclose(est.translation, TRUE.translation, atol=1e-8)


def test_umeyama_rejects_degenerate_input() -> None:
    with pytest.raises(ValueError):
        umeyama(np.zeros((5, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError):
        umeyama(points(2), points(2))


def test_sim3_inverse_and_matrix_agree() -> None:
    p = points(5)
    np.testing.assert_allclose(TRUE.inverse().apply(TRUE.apply(p)), p, atol=1e-9)
    h = np.c_[p, np.ones(5)] @ TRUE.matrix().T
    np.testing.assert_allclose(h[:, :3], TRUE.apply(p), atol=1e-9)
    back = Sim3.from_matrix(TRUE.matrix())
    assert back.scale == pytest.approx(TRUE.scale)


def test_ransac_finds_the_similarity_among_40_percent_outliers() -> None:
    rng = np.random.default_rng(1)
    src = points(100, seed=2)
    dst = TRUE.apply(src) + rng.normal(0, 0.01, (100, 3))
    bad = rng.permutation(100)[:40]
    dst[bad] = rng.uniform(-20, 20, (40, 3)) + [0, 0, 30]
    res = ransac_umeyama(src, dst, iters=400, thresh=0.02, rng=np.random.default_rng(0))
    assert res is not None
    truth = np.ones(100, bool)
    truth[bad] = False
    assert (res.inliers == truth).mean() > 0.97
    assert res.sim3.scale == pytest.approx(TRUE.scale, rel=2e-3)
    np.testing.assert_allclose(res.sim3.rotation, TRUE.rotation, atol=2e-3)
    # the plain least-squares fit over everything is far off: the outliers matter
    assert abs(umeyama(src, dst).scale - TRUE.scale) > 0.05


def test_ransac_gives_up_without_consensus() -> None:
    rng = np.random.default_rng(3)
    assert ransac_umeyama(points(2), points(2), 50, 0.1) is None
    res = ransac_umeyama(points(60), rng.uniform(-50, 50, (60, 3)), 100, 0.001, rng=rng, relative=False)
    assert res is None or res.inliers.sum() <= 4
