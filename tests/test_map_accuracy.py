"""Map accuracy against a synthetic world's exact geometry (dinovo_slam/map_accuracy.py, `dinovo eval-map`).

Maps with known answers are built from the world's triangles directly (no rendering): points sampled on the
surface by this file's own sampler, moved along the surface normals, mixed with points far from any surface,
cut in half, or split into two passes of a revisit with the second one moved. One end-to-end test runs SLAM
on the first frames of the shared 150-frame drive and evaluates its map and its export with the CLI.
"""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dinovo_slam import map_accuracy as ma
from dinovo_slam.map_accuracy import MapAccuracyError, World
from dinovo_slam.synth import build_world
from dinovo_slam.types import Intrinsics

WORLD_FRAMES, REVISIT_FRAMES = 200, 60  # a ~140 m loop; the revisit drives its first 60 frames again
NEAR_M = 25.0  # test maps: surface within this of the camera path
RUN_FRAMES = 50
DINOVO = Path(sys.executable).parent / "dinovo"


@pytest.fixture(scope="module")
def synth_world():
    return build_world("driving_loop", WORLD_FRAMES, 0)  # planned only: the surface is built without textures


@pytest.fixture(scope="module")
def world(synth_world) -> World:
    return World.from_synth(synth_world)


@pytest.fixture(scope="module")
def revisit_world(synth_world) -> World:
    return World.from_synth(synth_world, np.r_[np.arange(WORLD_FRAMES), np.arange(REVISIT_FRAMES)])


def surface_points(world: World, n: int, seed: int, near: np.ndarray, radius: float = NEAR_M,
                   upright: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """n points uniform by area on the triangles, within `radius` of a camera centre in `near` (rejection
    sampling: this file's own sampler, not the module's), and the unit normal of each point's triangle."""
    rng = np.random.default_rng(seed)
    v, t = world.vertices, world.triangles
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    normal = cross / np.maximum(2 * area, 1e-12)[:, None]
    if upright:  # walls only (up is the world's -y, within a degree)
        area = np.where(np.abs(normal[:, 1]) < 0.2, area, 0.0)
    tree = cKDTree(near)
    pts, nrm = [], []
    while sum(len(p) for p in pts) < n:
        tri = rng.choice(len(t), 200_000, p=area / area.sum())
        r1, r2 = np.sqrt(rng.random(len(tri))), rng.random(len(tri))
        p = (1 - r1)[:, None] * a[tri] + (r1 * (1 - r2))[:, None] * b[tri] + (r1 * r2)[:, None] * c[tri]
        keep = np.isfinite(tree.query(p, distance_upper_bound=radius)[0])
        pts.append(p[keep])
        nrm.append(normal[tri[keep]])
    return np.concatenate(pts)[:n], np.concatenate(nrm)[:n]


def path(world: World) -> np.ndarray:
    return world.poses_wc[:, :3, 3]


# --- accuracy ------------------------------------------------------------------------------------------------
def test_points_on_the_surface_score_zero(world):
    pts, _ = surface_points(world, 4000, 1, path(world))
    f = ma.accuracy_figures(ma.surface_distance(world, pts))
    assert f["points"] == 4000
    assert f["median_m"] < 1e-3 and f["p90_m"] < 1e-3 and f["max_m"] < 5e-3
    assert f["fraction_within_m"] == {"0.1": 1.0, "0.2": 1.0, "0.5": 1.0}


def test_map_moved_off_the_surface_by_0_3_m_scores_0_3_m(world):
    pts, n = surface_points(world, 4000, 2, path(world), upright=True)
    d = ma.surface_distance(world, pts + 0.3 * n)
    f = ma.accuracy_figures(d)
    assert abs(f["median_m"] - 0.3) < 0.01
    assert f["max_m"] <= 0.3 + 1e-3  # the point it came from is 0.3 m away
    # a few land near another face (a wall's foot near the ground, a neighbouring building, a pole)
    assert f["fraction_within_m"]["0.2"] < 0.15 and f["fraction_within_m"]["0.5"] == 1.0
    assert abs(f["mean_m"] - 0.3) < 0.02


def test_known_fraction_of_far_points_is_outside(world):
    on, _ = surface_points(world, 1000, 3, path(world))
    rng = np.random.default_rng(4)
    up = world.T_world_map[:3, 2]  # the map frame's z (up) in the world frame
    high = path(world)[rng.integers(0, WORLD_FRAMES, 250)] + np.outer(rng.uniform(60.0, 80.0, 250), up)
    f = ma.accuracy_figures(ma.surface_distance(world, np.concatenate([on, high])))
    assert f["points"] == 1250
    for k in ("0.1", "0.2", "0.5"):
        assert f["fraction_within_m"][k] == pytest.approx(0.8, abs=1e-9)
    assert f["p90_m"] > 10.0 and f["mean_m"] > 0.2 * 10.0 and f["median_m"] < 1e-3


# --- completeness --------------------------------------------------------------------------------------------
def two_walls() -> World:
    """A camera at the origin looking along +z at a wall 30 m away, a larger wall 38 m away hidden behind it."""
    quads = [(-20.0, 20.0, 30.0), (-40.0, 40.0, 38.0)]
    verts, tris = [], []
    for i, (lo, hi, z) in enumerate(quads):
        verts += [[lo, lo, z], [hi, lo, z], [hi, hi, z], [lo, hi, z]]
        tris += [[4 * i, 4 * i + 1, 4 * i + 2], [4 * i, 4 * i + 2, 4 * i + 3]]
    return World(np.array(verts, float), np.array(tris), np.eye(4)[None], np.zeros(1),
                 Intrinsics(100.0, 100.0, 31.5, 23.5), 64, 48, np.eye(4))


def test_visible_surface_is_what_the_camera_sees():
    w = two_walls()
    samples = ma.sample_surface(w, np.zeros((1, 3)))
    vis = samples[ma.visible(w, samples, w.poses_wc)]
    area = (30.0 * 64 / 100) * (30.0 * 48 / 100)  # the image's footprint on the near wall
    assert abs(len(vis) - ma.SAMPLES_PER_M2 * area) < 0.1 * ma.SAMPLES_PER_M2 * area
    assert np.allclose(vis[:, 2], 30.0, atol=1e-4)  # nothing of the hidden wall
    assert np.all(np.abs(vis[:, 0]) <= 9.7) and np.all(np.abs(vis[:, 1]) <= 7.3)
    # a dense map of the near wall's left half covers half of it; a map of the hidden wall covers nothing
    g = np.stack(np.meshgrid(np.arange(-12.0, 0.0, 0.2), np.arange(-9.0, 9.0, 0.2)), -1).reshape(-1, 2)
    left = np.c_[g, np.full(len(g), 30.0)]
    assert ma.completeness(w, left, w.poses_wc)["fraction"] == pytest.approx(0.5, abs=0.05)
    hidden = np.c_[g * 2, np.full(len(g), 38.0)]
    assert ma.completeness(w, hidden, w.poses_wc)["fraction"] == 0.0


def test_completeness_of_a_dense_sample_and_of_half_of_it(world):
    cams = world.poses_wc[::4]
    dense, _ = surface_points(world, 400_000, 5, path(world), radius=ma.MAX_RANGE_M + 1.0)
    full = ma.completeness(world, dense, cams)
    assert full["visible_samples"] > 10_000 and full["cameras"] == WORLD_FRAMES // 4
    assert full["fraction"] > 0.97
    # cut along the map frame's x = 0 (the loop's centre line): the share of the visible surface on that side
    to_map = np.linalg.inv(world.T_world_map)

    def map_x(p: np.ndarray) -> np.ndarray:
        return p @ to_map[0, :3] + to_map[0, 3]

    samples = ma.sample_surface(world, cams[:, :3, 3])
    vis = samples[ma.visible(world, samples, cams)]
    share = float(np.mean(map_x(vis) < 0.0))
    assert 0.3 < share < 0.7
    half = ma.completeness(world, dense[map_x(dense) < 0.0], cams)
    assert half["fraction"] == pytest.approx(share, abs=0.02)
    assert ma.completeness(world, np.zeros((0, 3)), cams)["fraction"] == 0.0


# --- consistency ---------------------------------------------------------------------------------------------
def two_pass_map(w: World, gap: float, noise: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Surface points of the revisited stretch seen by each pass, the second pass moved `gap` along the
    surface normals (a double wall), both with `noise` (m, along the normals); rows: each point's pass."""
    (rev,) = ma.find_passes(w, np.arange(len(w.poses_wc)))
    a0, a1 = sorted(rev.earlier)
    b0, b1 = rev.frames
    rng = np.random.default_rng(seed)
    region = path(w)[a0:a1 + 1]
    pa, na = surface_points(w, 6000, seed, region, radius=15.0)
    pb, nb = surface_points(w, 6000, seed + 1, region, radius=15.0)
    pa = pa + (noise * rng.standard_normal(len(pa)))[:, None] * na
    pb = pb + (gap + noise * rng.standard_normal(len(pb)))[:, None] * nb
    rows = np.r_[rng.integers(a0, a1 + 1, len(pa)), rng.integers(b0, b1 + 1, len(pb))]
    return np.concatenate([pa, pb]), rows


def test_revisit_is_found_on_the_ground_truth_path(revisit_world, world):
    (rev,) = ma.find_passes(revisit_world, np.arange(WORLD_FRAMES + REVISIT_FRAMES))
    assert rev.direction == "same"
    assert WORLD_FRAMES - 5 <= rev.frames[0] <= WORLD_FRAMES + 5 and rev.frames[1] == WORLD_FRAMES + REVISIT_FRAMES - 1
    assert rev.earlier[0] <= 5 and abs(rev.earlier[1] - (REVISIT_FRAMES - 1)) <= 4  # the latest frame within 3 m
    assert ma.find_passes(world, np.arange(WORLD_FRAMES)) == []  # a plain loop only touches its start


@pytest.mark.parametrize("gap", [0.0, 0.4])
def test_two_pass_gap_is_the_double_wall(revisit_world, gap):
    pts, rows = two_pass_map(revisit_world, gap, noise=0.1, seed=10)
    c = ma.consistency(revisit_world, pts, rows, np.arange(len(revisit_world.poses_wc)))
    assert c is not None and len(c["revisits"]) == 1
    assert c["points_used"] > 2000
    assert abs(c["median_m"] - gap) < 0.05
    assert c["revisits"][0]["first_pass_points"] == 6000 and c["revisits"][0]["second_pass_points"] == 6000


def test_consistency_is_none_without_a_revisit_and_ignores_unlabelled_points(world, revisit_world):
    pts, _ = surface_points(world, 500, 11, path(world))
    assert ma.consistency(world, pts, np.zeros(len(pts), np.int64), np.arange(WORLD_FRAMES)) is None
    c = ma.consistency(revisit_world, pts, np.full(len(pts), -1), np.arange(len(revisit_world.poses_wc)))
    assert c is not None and c["points_used"] == 0 and c["median_m"] is None


def test_evaluate_map_puts_it_together(revisit_world):
    pts, rows = two_pass_map(revisit_world, 0.4, noise=0.0, seed=12)
    acc = ma.evaluate_map(revisit_world, np.r_[pts, [[np.nan, 0.0, 0.0]]], point_rows=np.r_[rows, 0])
    f = acc.figures
    assert f["points"] == len(pts)  # the non-finite point is left out
    assert abs(f["consistency"]["median_m"] - 0.4) < 0.03
    assert 0.0 < f["completeness"]["fraction"] < 0.9  # one stretch of the loop only
    assert abs(np.median(acc.distances[len(pts) // 2:]) - 0.4) < 0.03  # the second pass is 0.4 m off


# --- files and errors ----------------------------------------------------------------------------------------
def write_world_folder(root: Path, frames: int = 30) -> Path:
    """A synthetic world's folder without images: world.json, poses, times (enough for the evaluation)."""
    from dinovo_slam.synth.writer import write_layout

    w = build_world("driving_loop", frames, 0, 64, 20)
    write_layout(w, root)
    (root / "world.json").write_text(json.dumps(w.describe()))
    return root


def test_clear_errors(tmp_path):
    with pytest.raises(MapAccuracyError, match="no world.json"):
        ma.load_world(tmp_path)
    with pytest.raises(MapAccuracyError, match="world folder not found"):
        ma.load_world(tmp_path / "nowhere")
    world_dir = write_world_folder(tmp_path / "world")
    assert ma.find_world_dir(world_dir / "sequences" / "00") == world_dir
    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(MapAccuracyError, match="no map.npz or map.ply"):
        ma.evaluate_run(run, world_dir)
    from dinovo_slam.map_io import write_ply

    write_ply(run / "map.ply", np.zeros((5, 3)))
    with pytest.raises(MapAccuracyError, match="no trajectory_tum.txt"):
        ma.evaluate_run(run, world_dir)
    with pytest.raises(MapAccuracyError, match="map file not found"):
        ma.evaluate_run(run, world_dir, map_file=run / "export" / "map.ply")
    info = json.loads((world_dir / "world.json").read_text())
    info["seed"] = 1  # another world than the poses file's
    (world_dir / "world.json").write_text(json.dumps(info))
    with pytest.raises(MapAccuracyError, match="camera path"):
        ma.load_world(world_dir)


def test_evaluate_run_undoes_the_estimates_similarity(tmp_path):
    """A run folder written by hand: the ground truth seen through a known similarity (scale 0.2, turned,
    moved) as the estimate, and surface points seen through the same similarity as its map. The alignment
    brings the map back onto the surface, and each point's pass comes from its first observation."""
    from dinovo_slam.map_io import MapData, load_map, save_map, write_ply
    from dinovo_slam.trajectory import Trajectory, write_tum

    world_dir = write_world_folder(tmp_path / "world", 40)
    w = ma.load_world(world_dir)
    c, s_ = np.cos(0.7), np.sin(0.7)
    R, t, scale = np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]]), np.array([3.0, -1.0, 2.0]), 0.2

    def to_estimate(p: np.ndarray) -> np.ndarray:  # the inverse of what the alignment must find
        return scale * (p - t) @ R

    run = tmp_path / "run"
    run.mkdir()
    start, stride = 4, 2  # the run read rows 4, 6, ..., 38: its frame f is row 4 + 2 f
    rows = np.arange(start, 40, stride)
    est = w.poses_wc[rows].copy()
    est[:, :3, :3] = np.einsum("ji,njk->nik", R, w.poses_wc[rows, :3, :3])
    est[:, :3, 3] = to_estimate(w.poses_wc[rows, :3, 3])
    write_tum(run / "trajectory_tum.txt", Trajectory(w.times[rows], est))
    (run / "config.yaml").write_text(f"data:\n  start: {start}\n  stride: {stride}\n")
    pts, _ = surface_points(w, 2000, 20, path(w), radius=15.0)
    ids = np.arange(len(pts), dtype=np.int64)
    host = ids % len(rows)
    save_map(run / "map.npz", MapData(np.arange(len(rows)), est, np.array([50.0, 50.0, 32.0, 10.0]),
                                      np.array([64, 20]), ids, to_estimate(pts), np.zeros((len(pts), 3), np.uint8),
                                      np.r_[ids, ids], np.r_[host, np.minimum(host + 2, len(rows) - 1)],
                                      np.zeros((2 * len(pts), 2), np.float32)))
    acc = ma.evaluate_run(run, world_dir)
    f = acc.figures
    assert f["sim3_scale"] == pytest.approx(1 / scale, rel=1e-6) and f["ate_rmse_m"] < 1e-6
    assert f["points"] == 2000 and f["median_m"] < 1e-3 and f["max_m"] < 5e-3
    np.testing.assert_allclose(acc.points_w, pts, atol=1e-6)
    np.testing.assert_array_equal(ma._first_observations(load_map(run / "map.npz")), host)
    np.testing.assert_array_equal(acc.point_rows, start + stride * host)
    write_ply(run / "world.ply", pts)  # already in the world frame: taken as it is
    g = ma.evaluate_run(run, world_dir, map_file=run / "world.ply", map_frame="world").figures
    assert g["map"] == "world.ply" and g["points"] == 2000 and g["median_m"] < 1e-3
    e = ma.evaluate_run(run, world_dir, map_file=run / "world.ply").figures  # taken for the estimate's frame
    assert e["median_m"] > 1.0


def test_a_revisit_sequence_names_its_world(tmp_path):
    from dinovo_slam.synth.revisit import revisit_sequence

    frames, extra = 30, 10
    loop = write_world_folder(tmp_path / "loop", frames)
    for k in range(frames):  # revisit_sequence links the loop's images; their content does not matter here
        (loop / "sequences" / "00" / "image_2" / f"{k:06d}.png").write_bytes(b"")
    seq = revisit_sequence(loop / "sequences" / "00", extra, tmp_path / "revisit")
    info = json.loads((tmp_path / "revisit" / "world.json").read_text())
    assert info["revisit"]["frame_order"] == list(range(frames)) + list(range(extra))
    w = ma.load_world(seq)  # found above the sequence folder; poses checked against the rebuilt world
    assert len(w.poses_wc) == frames + extra
    np.testing.assert_allclose(w.poses_wc[frames:], w.poses_wc[:extra])


def test_surface_is_the_scene_without_its_moving_cars():
    w = build_world("city", 160, 5, 64, 20)
    verts, tris = w.surface()  # geometry only, before the scene exists
    scene = w.scene
    assert scene.static_triangles < len(scene.triangles)  # the city has driving cars
    np.testing.assert_array_equal(tris, scene.triangles[:scene.static_triangles])
    np.testing.assert_array_equal(verts, scene.vertices)


def test_a_failing_map_accuracy_costs_a_warning_not_the_run(tmp_path, monkeypatch, caplog):
    from dinovo_slam.config import load_config
    from dinovo_slam.pipeline import Pipeline

    world_dir = write_world_folder(tmp_path / "world")
    p = Pipeline(load_config("default", []), world_dir / "sequences" / "00")
    p.run_dir, p.status = tmp_path / "run", "ok"
    p.run_dir.mkdir()
    (p.run_dir / "map.npz").write_bytes(b"")

    def broken(*args, **kwargs):
        raise ValueError("broken on purpose")

    monkeypatch.setattr(ma, "run_and_record", broken)
    metrics: dict = {"frames": 3}
    with caplog.at_level(logging.WARNING, logger="dinovo_slam"):
        p._map_accuracy(metrics)
    assert metrics == {"frames": 3}
    assert any("map accuracy" in r.getMessage() and "broken on purpose" in r.getMessage() for r in caplog.records)


# --- end to end ----------------------------------------------------------------------------------------------
def dinovo(*args, cwd: Path) -> subprocess.CompletedProcess:
    exe = [str(DINOVO)] if DINOVO.exists() else [sys.executable, "-m", "dinovo_slam.cli"]
    return subprocess.run([*exe, *map(str, args)], cwd=cwd, env=dict(os.environ, MPLBACKEND="Agg", COLUMNS="100"),
                          capture_output=True, text=True, timeout=300)


def test_eval_map_end_to_end_on_a_run_and_its_export(drive150, tmp_path):
    from dinovo_slam.config import load_config
    from dinovo_slam.export import export_run
    from dinovo_slam.pipeline import Pipeline

    cfg = load_config("default", [f"data.end={RUN_FRAMES}"])
    result = Pipeline(cfg, drive150, tmp_path / "out", show_progress=False).run()
    run, world_dir = result.run_dir, drive150.parents[1]
    auto = result.metrics["map_accuracy"]  # written by the run itself: world.json is above the data
    assert (run / "map_error.png").is_file() and auto["plot"] == "map_error.png"
    assert json.loads((run / "metrics.json").read_text())["map_accuracy"] == json.loads(json.dumps(auto))
    assert auto["map"] == "map.npz" and auto["points"] > 500 and auto["consistency"] is None
    assert auto["median_m"] < 0.4 and auto["fraction_within_m"]["0.5"] > 0.6  # a working map, aligned
    assert 0.0 < auto["completeness"]["fraction"] < 1.0

    (run / "map_error.png").unlink()
    res = dinovo("eval-map", run, world_dir, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "median distance" in res.stdout and "completeness" in res.stdout and "no revisit" in res.stdout
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["frames"] == RUN_FRAMES and metrics["ate_rmse_m"] == result.metrics["ate_rmse_m"]  # merged
    assert metrics["map_accuracy"]["median_m"] == pytest.approx(auto["median_m"], abs=1e-9)
    assert (run / "map_error.png").is_file()

    export_run(run, "ply")
    res = dinovo("eval-map", run, world_dir / "sequences" / "00", "--map", run / "export" / "map.ply", "--json",
                 cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    exported = json.loads(res.stdout)
    assert exported["map"] == "export/map.ply" and 0 < exported["points"] < auto["points"]
    assert exported["median_m"] < 0.4
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["map_accuracy_files"]["export/map.ply"] == exported
    assert metrics["map_accuracy"]["median_m"] == pytest.approx(auto["median_m"], abs=1e-9)  # kept
    assert (run / "export" / "map_error.png").is_file()

    res = dinovo("eval-map", world_dir, world_dir, cwd=tmp_path)  # a world folder is not a run folder
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip().startswith("error: ") and "no map.npz or map.ply" in res.stderr
