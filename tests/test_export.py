"""Map export from a real run on a synthetic world whose geometry is known: map.npz, PLY (read back with
open3d), camera line set, PNG and the COLMAP text model (read back with our parser).

One run of the synthetic drive (first 40 of 150 frames, 640x192) serves every test in this file.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dinovo_slam.colmap_io import (ColmapFormatError, PIXEL_SHIFT, image_name, quat_to_rot, read_colmap,
                                   read_points3d, rot_to_quat)
from dinovo_slam.config import load_config
from dinovo_slam.evaluation import umeyama_alignment
from dinovo_slam.export import MAX_FRUSTA, ExportError, ExportOptions, export_run
from dinovo_slam.map_io import load_map
from dinovo_slam.pipeline import Pipeline
from dinovo_slam.trajectory import read_trajectory

DRIVE_FRAMES, RUN_FRAMES, DEMO_FRAMES = 150, 40, 25


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, drive150) -> Path:
    drive = drive150
    cfg = load_config("default", ["output.save_plot=false", f"data.end={RUN_FRAMES}"])
    result = Pipeline(cfg, drive, tmp_path_factory.mktemp("export_run"), show_progress=False).run()
    assert result.metrics["initialized"] and result.status == "ok"
    return result.run_dir


@pytest.fixture(scope="module")
def gt_depth(drive150, run_dir):
    """Ground-truth poses and depth maps of the frames the run used."""
    from dinovo_slam.data import open_sequence

    cfg = load_config("default", [f"data.end={RUN_FRAMES}"])
    seq = open_sequence(drive150, cfg.data)
    return {f.index: (f.pose_wc, f.depth) for f in seq}


def test_map_npz_matches_the_run(run_dir):
    m = load_map(run_dir)
    assert m.num_frames >= 10 and m.num_points > 500
    assert m.poses_wc.shape == (m.num_frames, 4, 4) and m.points_w.shape == (m.num_points, 3)
    assert tuple(m.image_size) == (640, 192)
    assert np.isfinite(m.points_w).all()
    # every point is observed at least in its host frame, every observation is of a known point/frame
    assert set(m.obs_point.tolist()) == set(m.point_ids.tolist())
    assert np.isin(m.obs_frame, m.frame_ids).all()
    # keyframe poses are the trajectory's (the trajectory takes the backend's keyframe poses)
    traj = read_trajectory(run_dir / "trajectory_tum.txt")
    by_index = dict(zip(range(len(traj)), traj.positions))  # synthetic frames: index i at row i
    for f, T in zip(m.frame_ids, m.poses_wc):
        np.testing.assert_allclose(T[:3, 3], by_index[int(f)], atol=1e-5)


def test_map_points_lie_on_the_true_surfaces(run_dir, gt_depth):
    """Aligned to the ground truth by the keyframes' Sim(3), each point's depth in the frames that observe
    it matches the rendered depth there (a map that is right, not just written)."""
    m = load_map(run_dir)
    est = m.poses_wc[:, :3, 3]
    gt = np.array([gt_depth[int(f)][0][:3, 3] for f in m.frame_ids])
    R, t, s = umeyama_alignment(est.T, gt.T, with_scale=True)
    P = s * m.points_w @ R.T + t.reshape(1, 3)
    row = {int(p): i for i, p in enumerate(m.point_ids)}
    rel = []
    for p, f, xy in zip(m.obs_point, m.obs_frame, m.obs_xy):
        T_wc, depth = gt_depth[int(f)]
        z = (np.linalg.inv(T_wc) @ np.append(P[row[int(p)]], 1.0))[2]
        u, v = np.round(xy).astype(int)
        z_true = depth[v, u]
        if z_true > 0:
            rel.append(abs(z - z_true) / z_true)
    rel = np.array(rel)
    assert rel.size > 1000
    assert np.median(rel) < 0.03, np.median(rel)


def test_colmap_model_reads_back(run_dir, tmp_path):
    m = load_map(run_dir)
    res = export_run(run_dir, "colmap", tmp_path)
    model = read_colmap(res.files["colmap"])
    assert len(model.cameras) == 1
    cam = model.cameras[1]
    assert cam.model == "PINHOLE" and (cam.width, cam.height) == (640, 192)
    fx, fy, cx, cy = m.intrinsics
    np.testing.assert_allclose(cam.params, [fx, fy, cx + PIXEL_SHIFT, cy + PIXEL_SHIFT])
    assert len(model.images) == m.num_frames and len(model.points) == m.num_points
    for f, T in zip(m.frame_ids, m.poses_wc):
        img = model.images[int(f) + 1]
        assert img.name == image_name(int(f))
        np.testing.assert_allclose(img.T_wc(), T, atol=1e-9)  # camera centre and orientation
    for i, p in enumerate(m.point_ids):
        pt = model.points[int(p) + 1]
        np.testing.assert_allclose(pt.xyz, m.points_w[i], atol=1e-9)
        np.testing.assert_array_equal(pt.rgb, m.colors[i])
    assert sum(len(pt.image_ids) for pt in model.points.values()) == m.obs_point.size
    # tracks and 2-D points agree, and 2-D points reproject (COLMAP pixel convention) within a pixel
    errs = []
    for pt in list(model.points.values())[::7]:
        for iid, idx in zip(pt.image_ids, pt.point2d_idxs):
            img = model.images[int(iid)]
            assert img.point3d_ids[idx] == pt.point_id
            q = img.T_cw()[:3, :3] @ pt.xyz + img.T_cw()[:3, 3]
            uv = np.array([cam.params[0] * q[0] / q[2] + cam.params[2], cam.params[1] * q[1] / q[2] + cam.params[3]])
            errs.append(np.linalg.norm(uv - img.xys[idx]))
    assert np.median(errs) < 1.0, np.median(errs)
    assert abs(np.median(errs) - np.median([p.error for p in model.points.values()])) < 0.5


def test_ply_export_reads_back_with_open3d(run_dir, tmp_path):
    import open3d as o3d

    m = load_map(run_dir)
    # without filtering, the cloud is the map, point for point
    res = export_run(run_dir, "ply", tmp_path / "raw", ExportOptions(landmark_filter=False, voxel=0,
                                                                     remove_outliers=False, png=False))
    pc = o3d.io.read_point_cloud(str(res.files["map"]))
    assert len(pc.points) == m.num_points
    np.testing.assert_allclose(np.asarray(pc.points), m.points_w, atol=1e-4 * np.abs(m.points_w).max())
    np.testing.assert_allclose(np.asarray(pc.colors) * 255, m.colors, atol=0.51)
    # the camera line set: keyframe centres first, then 4 corners per frustum
    ls = o3d.io.read_line_set(str(res.files["cameras"]))
    n_frusta = min(m.num_frames, MAX_FRUSTA)
    assert len(ls.points) == m.num_frames + 4 * n_frusta
    assert len(ls.lines) == m.num_frames - 1 + 8 * n_frusta
    np.testing.assert_allclose(np.asarray(ls.points)[:m.num_frames], m.poses_wc[:, :3, 3], atol=1e-6)


def test_ply_export_filters_and_renders(run_dir, tmp_path):
    import cv2
    import open3d as o3d

    m = load_map(run_dir)
    res = export_run(run_dir, "ply", tmp_path, ExportOptions(renderer="matplotlib"))
    pts = np.asarray(o3d.io.read_point_cloud(str(res.files["map"])).points)
    assert len(pts) == res.points_out
    assert 0.2 * m.num_points < len(pts) < m.num_points  # landmarks removed, a good part kept
    # the exported points are map points, unmoved (no voxel by default)
    d, _ = cKDTree(m.points_w).query(pts)
    assert d.max() < 1e-4 * np.abs(m.points_w).max()
    img = cv2.imread(str(res.files["png"]))
    assert img is not None and img.shape[0] > 100
    assert (img < 200).any()  # something was drawn on the white background
    report = json.loads((tmp_path / "export_ply.json").read_text())
    assert report == json.loads(json.dumps(res.summary()))
    assert sum(report["removed"].values()) == m.num_points - res.points_out  # every removal has its reason
    assert report["removed"]["far"] > 0 and set(report["removed"]) <= set(report["why"])
    assert report["metres_per_map_unit"] == pytest.approx(json.loads((run_dir / "metrics.json").read_text())
                                                          ["sim3_scale"])
    limits = report["landmark_filter"]["thresholds"]
    assert limits["range_limit_m"] == pytest.approx(limits["range_limit"] * report["metres_per_map_unit"])


def test_export_improves_the_maps_accuracy(run_dir, drive150, tmp_path):
    """eval-map of the export against the raw map on the same world: every accuracy figure is better, and a
    good part of the raw map's points within 0.2 m of the surface stays (on the 600-frame loop at least half
    does; this short drive has little drift, so its far points are less wrong and the range limit costs more)."""
    from dinovo_slam.map_accuracy import evaluate_run

    res = export_run(run_dir, "ply", tmp_path, ExportOptions(png=False))
    world = drive150.parents[1]
    raw = evaluate_run(run_dir, world)
    exported = evaluate_run(run_dir, world, map_file=res.files["map"])
    r, e = raw.figures, exported.figures
    assert e["median_m"] < r["median_m"] and e["p90_m"] < r["p90_m"] and e["mean_m"] < r["mean_m"]
    for k in ("0.1", "0.2", "0.5"):
        assert e["fraction_within_m"][k] > r["fraction_within_m"][k], k
    assert np.sum(exported.distances <= 0.2) >= 0.3 * np.sum(raw.distances <= 0.2)


def test_export_cli(run_dir, tmp_path):
    exe = Path(sys.executable).parent / "dinovo"
    out = tmp_path / "cli"
    proc = subprocess.run([str(exe), "export", str(run_dir), "--format", "colmap", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert len(read_colmap(out / "colmap").images) == load_map(run_dir).num_frames
    bad = subprocess.run([str(exe), "export", str(tmp_path / "nowhere")], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and "run folder not found" in bad.stderr


def test_export_of_a_run_without_map_is_a_clear_error(tmp_path):
    from dinovo_slam.map_io import MapFileError

    (tmp_path / "run").mkdir()
    with pytest.raises(MapFileError, match="map file not found"):
        export_run(tmp_path / "run", "ply")
    with pytest.raises(ExportError, match="unknown export format"):
        export_run(tmp_path / "run", "obj")  # type: ignore[arg-type]


def test_quaternions_round_trip_including_half_turns():
    rng = np.random.default_rng(0)
    Rs = [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]), np.eye(3)]
    for _ in range(50):
        q = rng.normal(size=4)
        Rs.append(quat_to_rot(q))
    for R in Rs:
        q = rot_to_quat(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(quat_to_rot(q), R, atol=1e-12)


def test_colmap_parser_names_file_and_line(tmp_path):
    f = tmp_path / "points3D.txt"
    f.write_text("# comment\n1 0 0 0 255 255 255 0.5 1 0\n2 0 0 zero 1 2 3 0.1\n")
    with pytest.raises(ColmapFormatError, match=r"points3D.txt:3"):
        read_points3d(f)
    f.write_text("1 0 0 0 255 255 255 0.5 1\n")  # a track entry without its POINT2D_IDX
    with pytest.raises(ColmapFormatError, match=r"points3D.txt:1"):
        read_points3d(f)


def test_demo_runs_both_presets_and_leaves_map_and_plot(drive150, tmp_path):
    """The demo on the cached 150-frame drive (first 25 frames): without and with loop closure."""
    from dinovo_slam.demo import run_demo

    drive_root = drive150.parents[1]
    (tmp_path / "worlds").mkdir()
    os.symlink(drive_root, tmp_path / "worlds" / f"driving_loop-{DRIVE_FRAMES}-s0")  # the cache is used
    lines: list[str] = []
    summary = run_demo(tmp_path, frames=DRIVE_FRAMES, overrides=[f"data.end={DEMO_FRAMES}"], show_progress=False,
                       printer=lines.append)
    assert [r["preset"] for r in summary["runs"]] == ["kitti", "kitti_loop"]
    for r in summary["runs"]:
        assert r["status"] == "ok" and r["frames"] == DEMO_FRAMES
        assert Path(r["map"]).is_file() and Path(r["plot"]).is_file()
        assert Path(r["run_dir"]).parent.parent == tmp_path / "runs"
    text = "\n".join(lines)
    assert "ATE RMSE without loop closure (kitti): " in text and "ATE RMSE with loop closure (kitti_loop): " in text
    assert text.count("run folder ") == 2
    for r in summary["runs"]:  # each run's folder, map and plot are printed
        assert f"run folder {r['run_dir']}" in text and r["map"] in text and r["plot"] in text
    # the full summary goes to a file the printout names, not to the console
    summary_file = tmp_path / "demo_summary.json"
    assert lines[-1] == f"summary of both runs (JSON): {summary_file}"
    assert json.loads(summary_file.read_text()) == json.loads(json.dumps(summary))
    assert "{" not in text
