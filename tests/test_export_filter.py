"""The export's landmark rule (dinovo_slam/landmark_quality.py) on synthetic maps whose bad points are known.

A camera drives 10 keyframes straight ahead; well-triangulated landmarks on two walls beside the road are seen
by several keyframes with 0.2 px noise. Planted among them: landmarks seen from two keyframes along near-parallel
rays and put at a wrong (near) depth, landmarks moved off what their observations say (large residuals), one
behind its cameras, one seen from a single keyframe, and far landmarks on distant facades. Each test of the rule
must remove exactly its own kind, for its own reason, and keep the rest; export_ply.json must count them.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from dinovo_slam.export import ExportError, ExportOptions, best_per_voxel, export_run
from dinovo_slam.landmark_quality import (FAR_RANGE_FRACTION, REASONS, KeepRule, LandmarkError, judge,
                                          landmark_stats)
from dinovo_slam.map_io import MapData, load_map, save_map

W, H, F = 640, 192, 320.0
KEYFRAMES, STEP = 10, 1.0  # camera centres (0, 0, k * STEP), looking along +z
NOISE_PX = 0.2
FRAME_ID_STRIDE = 3  # keyframe ids are not rows
POINT_ID_BASE = 100


def cameras() -> np.ndarray:
    T = np.tile(np.eye(4), (KEYFRAMES, 1, 1))
    T[:, 2, 3] = STEP * np.arange(KEYFRAMES)
    return T


def project(T: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, bool]:
    q = T[:3, :3].T @ (X - T[:3, 3])
    if q[2] <= 0.5:
        return np.zeros(2), False
    uv = np.array([F * q[0] / q[2] + (W - 1) / 2, F * q[1] / q[2] + (H - 1) / 2])
    return uv, bool(0 <= uv[0] <= W - 1 and 0 <= uv[1] <= H - 1)


class Builder:
    """Landmarks with their observations; `kind` names what each one was made to be."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.T = cameras()
        self.points: list[np.ndarray] = []
        self.kind: list[str] = []
        self.obs: list[tuple[int, int, np.ndarray]] = []  # (point row, keyframe row, pixel)

    def add(self, estimate: np.ndarray, kind: str, truth: np.ndarray | None = None,
            frames: list[int] | None = None, noise: float = NOISE_PX) -> int:
        """A landmark at `estimate`, observed where `truth` (default: the estimate) projects, in `frames`
        (default: every keyframe that sees the truth)."""
        truth = estimate if truth is None else truth
        row = len(self.points)
        for k in range(KEYFRAMES) if frames is None else frames:
            uv, inside = project(self.T[k], truth)
            if inside or frames is not None:
                self.obs.append((row, k, uv + self.rng.normal(0.0, noise, 2)))
        self.points.append(np.asarray(estimate, float))
        self.kind.append(kind)
        return row

    def wall_points(self, n: int, z: tuple[float, float], x: float, kind: str) -> None:
        added = 0
        while added < n:
            X = np.array([x * self.rng.choice([-1.0, 1.0]), self.rng.uniform(-1.0, 1.5), self.rng.uniform(*z)])
            seen = sum(project(T, X)[1] for T in self.T)
            if seen >= 3:
                self.add(X, kind)
                added += 1

    def map(self, scale: float = 1.0) -> MapData:
        P = len(self.points)
        point, frame, xy = (np.array(v) for v in zip(*self.obs))
        T = self.T.copy()
        T[:, :3, 3] *= scale
        return MapData(np.arange(KEYFRAMES, dtype=np.int64) * FRAME_ID_STRIDE, T,
                       np.array([F, F, (W - 1) / 2, (H - 1) / 2]), np.array([W, H]),
                       POINT_ID_BASE + np.arange(P, dtype=np.int64), scale * np.stack(self.points),
                       np.full((P, 3), 128, np.uint8), POINT_ID_BASE + point.astype(np.int64),
                       frame.astype(np.int64) * FRAME_ID_STRIDE, xy.astype(np.float32))


def planted_map(seed: int = 0) -> tuple[MapData, np.ndarray, Builder]:
    b = Builder(seed)
    b.wall_points(300, (12.0, 26.0), 4.0, "good")  # beside the road, 4 to 16 from the nearest camera
    b.wall_points(60, (45.0, 60.0), 30.0, "far")  # distant facades: well triangulated, but far
    for k in range(8):  # two keyframes, near-parallel rays, put at a tenth of the true depth
        truth = np.array([0.2 + 0.05 * k, 0.1, 60.0 + 5 * k])
        C = b.T[8, :3, 3]
        b.add(C + (truth - C) * 0.1, "parallel", truth=truth, frames=[8, 9], noise=0.0)
    for k in range(6):  # well-triangulated geometry, but 0.3 off what the observations say
        X = np.array([4.0, 0.2 * k, 12.0 + 0.5 * k])
        b.add(X + np.array([0.0, 0.3, 0.0]), "residual", truth=X)
    X = np.array([1.0, 0.0, 20.0])
    b.add(np.array([1.0, 0.0, -5.0]), "behind", truth=X, frames=[0, 1, 2])
    b.add(np.array([-4.0, 0.5, 15.0]), "single", frames=[5])
    return b.map(), np.array(b.kind), b


def nearest_range(b: Builder) -> np.ndarray:
    """The test's own range: distance from each landmark to its nearest observing keyframe centre."""
    r = np.full(len(b.points), np.inf)
    for row, k, _ in b.obs:
        r[row] = min(r[row], float(np.linalg.norm(b.points[row] - b.T[k, :3, 3])))
    return r


EXPECTED = {"single": "too_few_observations", "behind": "behind_camera", "residual": "large_residual",
            "parallel": "uncertain_depth", "far": "far"}


def reasons(m: MapData, rule: KeepRule | None = None) -> np.ndarray:
    j = judge(landmark_stats(m), rule)
    return np.array(["kept", *REASONS])[j.reason]


def test_each_planted_kind_goes_for_its_own_reason_and_good_points_stay():
    m, kind, b = planted_map()
    why = reasons(m)
    for k, reason in EXPECTED.items():
        assert (why[kind == k] == reason).all(), (k, why[kind == k])
    good = kind == "good"
    r = nearest_range(b)
    limit = FAR_RANGE_FRACTION * np.median(r)
    assert limit > 9.0  # the planted bad ones lie well inside it: only their own test can catch them
    assert (r[kind == "parallel"] < limit).all() and (r[kind == "residual"] < limit).all()
    np.testing.assert_array_equal(why[good] == "kept", r[good] <= limit)  # good ones go only when far
    assert (why[good] == "kept").sum() > 0.4 * good.sum()
    parallax = landmark_stats(m).parallax_deg  # reported in export_ply.json
    assert parallax[kind == "parallel"].max() < 0.2 < 2.0 < np.median(parallax[good])


def test_without_each_test_its_planted_points_survive():
    """A rule that lacks a test keeps what only that test removes: the planted points are no accident."""
    m, kind, _ = planted_map()
    assert (reasons(m, KeepRule(residual_sigmas=np.inf, min_residual_px=np.inf))[kind == "residual"] == "kept").all()
    assert (reasons(m, KeepRule(max_relative_sigma=np.inf))[kind == "parallel"] == "kept").all()
    assert (reasons(m, KeepRule(far_range_fraction=0.0))[kind == "far"] == "kept").all()


def test_rule_reads_the_same_in_any_unit():
    """Monocular maps have arbitrary units: the same map 7 times larger loses the same landmarks."""
    _, _, b = planted_map()
    np.testing.assert_array_equal(reasons(b.map()), reasons(b.map(scale=7.0)))


def test_export_writes_the_kept_points_and_counts_the_reasons(tmp_path):
    import open3d as o3d

    m, kind, _ = planted_map()
    run = tmp_path / "run"
    run.mkdir()
    save_map(run / "map.npz", m)
    res = export_run(run, "ply", options=ExportOptions(png=False))
    report = json.loads((run / "export" / "export_ply.json").read_text())
    why = reasons(m)
    for k, reason in EXPECTED.items():
        assert report["removed"][reason] == int(np.sum(why == reason)) >= int(np.sum(kind == k))
    assert report["removed"]["voxel_duplicate"] == 0 and report["removed"]["statistical_outlier"] == 0
    assert sum(report["removed"].values()) == report["points_in"] - report["points_out"]
    assert set(report["why"]) == {*REASONS, "voxel_duplicate", "statistical_outlier"}
    assert report["metres_per_map_unit"] is None and report["voxel_m"] is None  # no ground truth here
    pts = np.asarray(o3d.io.read_point_cloud(str(res.files["map"])).points)
    assert len(pts) == res.points_out == int(np.sum(why == "kept"))
    np.testing.assert_allclose(pts, m.points_w[why == "kept"], atol=1e-4)


def test_voxel_keeps_the_best_determined_landmark_and_takes_metres_with_a_scale(tmp_path):
    m, _, _ = planted_map()
    # a second copy of one good landmark, 0.01 beside it, seen from one more keyframe pair only: worse
    b = Builder(1)
    b.wall_points(300, (12.0, 26.0), 4.0, "good")
    twin = b.add(b.points[0] + 0.01, "twin", frames=[0, 1])
    m = b.map()
    run = tmp_path / "run"
    run.mkdir()
    save_map(run / "map.npz", m)
    with pytest.raises(ExportError, match="metric scale"):
        export_run(run, "ply", options=ExportOptions(voxel_m=0.05, png=False))
    (run / "metrics.json").write_text(json.dumps({"sim3_scale": 2.0}))  # 2 m per map unit
    res = export_run(run, "ply", options=ExportOptions(voxel_m=0.1, landmark_filter=False, png=False))
    assert res.voxel == pytest.approx(0.05)
    report = res.summary()
    assert report["voxel_m"] == pytest.approx(0.1) and report["metres_per_map_unit"] == 2.0
    assert report["removed"]["voxel_duplicate"] >= 1
    rows = best_per_voxel(m.points_w, landmark_stats(m).sigma_unit, 0.05)
    assert 0 in rows and twin not in rows
    with pytest.raises(ExportError, match="not both"):
        export_run(run, "ply", options=ExportOptions(voxel=0.01, voxel_m=0.1, png=False))


def test_observations_of_unknown_points_are_a_clear_error():
    m, _, _ = planted_map()
    m.obs_point = m.obs_point.copy()
    m.obs_point[0] = 10**9
    with pytest.raises(LandmarkError, match="does not hold|it does not hold"):
        landmark_stats(m)


def test_old_map_files_still_read(tmp_path):
    """The export reads map.npz as written before it (format 1): no new fields are needed."""
    m, _, _ = planted_map()
    save_map(tmp_path / "map.npz", m)
    np.testing.assert_array_equal(load_map(tmp_path / "map.npz").obs_point, m.obs_point)
