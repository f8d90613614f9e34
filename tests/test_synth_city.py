"""The `city` world: KITTI's camera, a street grid with turns, revisits on long tours, moving cars, exposure
changes and grey images. Everything about the route is checked from the poses themselves, not the plan."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from dinovo_slam.synth import build_world, parse_size, render_world, textures
from dinovo_slam.synth.city import CAR_SIZE_M, vehicle_boxes_from_json

FPS = 10.0


@pytest.fixture(scope="module")
def drive():
    return build_world("city", frames=500, seed=0, width=160, height=48)


@pytest.fixture(scope="module")
def tour():
    return build_world("city", frames=4500, seed=0, width=160, height=48)


def ground_track(world) -> tuple[np.ndarray, np.ndarray]:
    """Camera positions in the ground plane (metres, 2D) and the heading of the motion (rad, unwrapped)."""
    up = -np.array(world.describe()["gravity_world"])
    e1 = np.array([1.0, 0.0, 0.0]) - up[0] * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    p = world.poses_wc[:, :3, 3]
    xy = np.stack([p @ e1, p @ e2], 1)
    d = np.gradient(xy, axis=0)
    return xy, np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


def measured_turns(world) -> list[tuple[int, int, float, float]]:
    """(first frame, last frame, heading change in degrees, radius in metres) of every turn in the poses."""
    xy, psi = ground_track(world)
    omega = np.convolve(np.gradient(psi) * FPS, np.ones(5) / 5, mode="same")  # rad/s
    speed = np.linalg.norm(np.gradient(xy, axis=0), axis=1) * FPS
    turning = np.abs(omega) > np.radians(5.0)
    out = []
    k = 0
    while k < len(psi):
        if not turning[k]:
            k += 1
            continue
        k1 = k
        while k1 + 1 < len(psi) and turning[k1 + 1] and np.sign(omega[k1 + 1]) == np.sign(omega[k]):
            k1 += 1
        a, b = max(k - 3, 0), min(k1 + 3, len(psi) - 1)
        angle = float(np.degrees(psi[b] - psi[a]))
        if abs(angle) > 45.0 and 0 < k and k1 < len(psi) - 1:  # a whole turn, inside the sequence
            core = np.arange(k, k1 + 1)
            core = core[np.abs(omega[core]) >= 0.8 * np.abs(omega[core]).max()]
            out.append((k, k1, angle, float(np.median(speed[core] / np.abs(omega[core])))))
        k = k1 + 1
    return out


# ------------------------------------------------------------------------------------------- camera

def test_default_camera_is_kitti_00_02():
    w = build_world("city", frames=2)
    assert (w.width, w.height, w.fps) == (1241, 376, 10.0)
    K = w.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy) == (718.856, 718.856, 607.1928, 185.2157)


def test_smaller_sizes_scale_the_intrinsics():
    w = build_world("city", frames=2, width=640, height=192)
    K = w.intrinsics
    sx, sy = 640 / 1241, 192 / 376
    np.testing.assert_allclose([K.fx, K.fy], [718.856 * sx, 718.856 * sy], rtol=1e-12)
    np.testing.assert_allclose([K.cx, K.cy], [(607.1928 + 0.5) * sx - 0.5, (185.2157 + 0.5) * sy - 0.5], rtol=1e-12)
    assert build_world("city", frames=2, width=620).height == 188  # the other side keeps the aspect


# -------------------------------------------------------------------------------------------- route

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_500_frame_drive_turns_at_least_four_times(seed):
    w = build_world("city", frames=500, seed=seed)
    turns = measured_turns(w)
    assert len(turns) >= 4, turns
    for k0, k1, angle, radius in turns:
        assert 80.0 < abs(angle) < 100.0, (k0, angle)
        assert 5.0 <= radius <= 21.0, (k0, radius)
    _, psi = ground_track(w)
    total = sum(abs(t[2]) for t in turns)
    assert abs(total - 90.0 * len(turns)) < 5.0 * len(turns)
    end = turns[-1][1] + 10  # (a turn may be under way at the end)
    assert np.abs(np.diff(psi[:end])).sum() < np.radians(total + 25.0)  # straight between the turns
    layout = w.describe()["layout"]
    planned = [t for t in layout["turns"] if t["frames"][1] < 499 and t["frames"][0] > 0]
    assert len(planned) == len(turns)
    for t, (k0, k1, angle, radius) in zip(planned, turns):
        assert abs(t["angle_deg"] - angle) < 10.0 and abs(t["radius_m"] - radius) < 0.2 * t["radius_m"] + 1.0
        assert t["frames"][0] <= k1 and k0 <= t["frames"][1]
    assert w.is_loop is False and np.allclose(w.poses_wc[0], np.eye(4))


def test_radii_are_random_with_a_minority_of_sharp_corners(tour):
    radii = np.array([t["radius_m"] for t in tour.describe()["layout"]["turns"]])
    assert len(radii) >= 15
    assert np.all((radii >= 6.0) & (radii <= 20.0))
    sharp = radii < 9.5
    assert 0 < sharp.sum() < 0.5 * len(radii)
    assert np.ptp(radii[~sharp]) > 4.0


def test_short_drives_turn_too():
    for seed in (0, 1):
        assert len(measured_turns(build_world("city", frames=160, seed=seed))) >= 1


@pytest.mark.parametrize("which", ["drive", "tour"])
def test_speed_and_vibration(which, request):
    w = request.getfixturevalue(which)
    p = w.poses_wc[:, :3, 3]
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) * FPS
    assert speed.min() > 4.9 and speed.max() < 12.6
    assert 8.0 < np.percentile(speed, 50) < 12.0  # mostly on straights
    up = -np.array(w.describe()["gravity_world"])
    height = p @ up
    assert 0.005 < np.std(height) < 0.05  # a few cm of bob
    pitch = np.degrees(np.arcsin(w.poses_wc[:, :3, 2] @ up))
    roll = np.degrees(np.arcsin(w.poses_wc[:, :3, 0] @ up))
    jitter = lambda a: np.std(a - np.convolve(a, np.ones(15) / 15, mode="same")[:len(a)])  # noqa: E731
    assert 0.15 < jitter(pitch[10:-10]) < 0.6 and 0.15 < jitter(roll[10:-10]) < 0.6
    assert np.abs(pitch).max() < 3.0 and np.abs(roll).max() < 2.0


def _revisit_runs(world, same_m=3.0, opposite_m=6.7, tol_deg=20.0, gap=150, bridge=40) -> dict[str, list]:
    """Runs of frames that pass within `same_m` (heading within tol) or `opposite_m` (heading within tol of a
    half-turn: the other lane) of a frame at least `gap` frames earlier; a run bridges up to `bridge`
    frames (a corner turned at another radius) and is mostly matched frames."""
    xy, psi = ground_track(world)
    tree = cKDTree(xy)
    flags = {"same": np.zeros(len(xy), bool), "opposite": np.zeros(len(xy), bool)}
    for k, near in enumerate(tree.query_ball_point(xy, opposite_m)):
        j = np.array([i for i in near if i <= k - gap], int)
        if j.size == 0:
            continue
        c = np.cos(psi[k] - psi[j])
        dist = np.linalg.norm(xy[j] - xy[k], axis=1)
        flags["same"][k] = bool(((c > np.cos(np.radians(tol_deg))) & (dist < same_m)).any())
        flags["opposite"][k] = bool((c < -np.cos(np.radians(tol_deg))).any())
    runs = {}
    for name, f in flags.items():
        hits = np.flatnonzero(f)
        parts = np.split(hits, np.flatnonzero(np.diff(hits) > bridge + 1) + 1) if hits.size else []
        runs[name] = [(int(p[0]), int(p[-1])) for p in parts
                      if p[-1] - p[0] >= 19 and p.size >= 0.8 * (p[-1] - p[0] + 1)]
    return runs


def test_a_long_tour_closes_loops_and_drives_streets_again_both_ways(tour):
    assert tour.describe()["layout"]["route_mode"] == "tour"
    assert tour.path_length_m > 3000.0
    runs = _revisit_runs(tour)
    longest = {k: max((b - a + 1 for a, b in v), default=0) for k, v in runs.items()}
    assert longest["same"] >= 300 and longest["opposite"] >= 300, longest
    events = sorted(runs["same"] + runs["opposite"])
    separate = 1 + sum(1 for (a0, b0), (a1, b1) in zip(events[:-1], events[1:]) if a1 - b0 > 60)
    assert separate >= 4, events
    # world.json names the revisits: each recorded stretch is one the poses show
    layout = tour.describe()["layout"]
    assert layout["loops_closed"] >= 4
    recorded = layout["revisits"]
    for direction in ("same", "opposite"):
        assert max(r["frames"][1] - r["frames"][0] + 1 for r in recorded if r["direction"] == direction) >= 300
    for r in recorded:
        k = (r["frames"][0] + r["frames"][1]) // 2
        assert any(a <= k <= b for a, b in runs[r["direction"]]), r


def test_a_long_tour_crosses_intersections_from_several_directions(tour):
    layout = tour.describe()["layout"]
    nodes, frames = layout["route"]["nodes"], layout["route"]["node_frames"]
    _, psi = ground_track(tour)
    approaches: dict[tuple, set] = {}
    for prev, node, k in zip(nodes[:-1], nodes[1:], frames[1:]):
        if k < 0:
            continue
        came = (node[0] - prev[0], node[1] - prev[1])
        approaches.setdefault(tuple(node), set()).add(came)
    many = [n for n, dirs in approaches.items() if len(dirs) >= 3]
    assert len(many) >= 2, approaches
    # seen from the poses: the camera heads three ways (90 degrees apart) at one of them
    n = many[0]
    hs = [psi[max(k - 40, 0)] for prev, node, k in zip(nodes[:-1], nodes[1:], frames[1:])
          if tuple(node) == n and k >= 0]
    quadrants = {int(np.round(np.degrees(h) / 90.0)) % 4 for h in hs}
    assert len(quadrants) >= 3


def test_the_grid_grows_with_the_route():
    """The grid built is the route's neighbourhood: longer drives cover more blocks; longer tours get
    larger rings (a tour stays compact: it comes back)."""
    def blocks(frames: int, route: str) -> int:
        g = build_world("city", frames=frames, seed=3, route=route).describe()["layout"]["grid"]
        sizes = np.diff(g["x_m"]).tolist() + np.diff(g["y_m"]).tolist()
        assert all(60.0 + 12.0 - 1e-6 <= s <= 140.0 + 12.0 + 1e-6 for s in sizes)
        return (len(g["x_m"]) - 1) * (len(g["y_m"]) - 1)

    assert blocks(150, "drive") <= blocks(500, "drive") < blocks(2000, "drive")
    assert blocks(4500, "tour") < blocks(9000, "tour")


def test_route_modes():
    assert build_world("city", frames=600, seed=0).describe()["layout"]["route_mode"] == "drive"
    assert build_world("city", frames=600, seed=0, route="tour").describe()["layout"]["route_mode"] == "tour"
    with pytest.raises(ValueError, match="city"):
        build_world("driving_loop", frames=10, route="tour")
    with pytest.raises(ValueError, match="route"):
        build_world("city", frames=10, route="circle")


# --------------------------------------------------------------------------------------------- cars

def _car_frame(world, min_px: int = 40) -> int:
    """A frame where a moving car is in view, near enough to cover some pixels."""
    K = world.intrinsics
    for k in range(world.frames - 1):
        boxes, nxt = world.vehicle_boxes(k), world.vehicle_boxes(k + 1)
        T_cw = np.linalg.inv(world.poses_wc[k])
        for b, b1 in zip(boxes, nxt):
            c = world.T_wm @ np.array([b[0], b[1], 0.8, 1.0])
            z = (T_cw @ c)[:3]
            if b1[3] - b[3] > 0.3 and 6.0 < z[2] < 30.0 and abs(K.fx * z[0] / z[2]) < 0.4 * world.width:
                return k
    raise AssertionError("no moving car in view")


def _inside_a_car(world, k: int, pts_w: np.ndarray, tol: float = 0.05) -> np.ndarray:
    T_mw = np.linalg.inv(world.T_wm)
    pm = pts_w @ T_mw[:3, :3].T + T_mw[:3, 3]
    inside = np.zeros(len(pm), bool)
    for x, y, yaw, _ in world.vehicle_boxes(k):
        c, s = np.cos(yaw), np.sin(yaw)
        along = (pm[:, 0] - x) * c + (pm[:, 1] - y) * s
        across = -(pm[:, 0] - x) * s + (pm[:, 1] - y) * c
        inside |= ((np.abs(along) <= CAR_SIZE_M[0] / 2 + tol) & (np.abs(across) <= CAR_SIZE_M[1] / 2 + tol)
                   & (pm[:, 2] >= -tol) & (pm[:, 2] <= CAR_SIZE_M[2] + tol))
    return inside


def test_moving_cars_are_rendered_into_image_and_depth():
    w = build_world("city", frames=300, seed=0, width=320, height=97)
    k = _car_frame(w)
    K = w.intrinsics
    covered = []
    for frame in (k, k + 1):
        T = w.poses_wc[frame]
        rgb, depth = w.render(frame)
        rgb_static, depth_static = w.render_pose(T)
        car = np.abs(depth - depth_static) > 0.05
        assert car.sum() >= 30
        v, u = np.nonzero(car)
        z = depth[v, u].astype(np.float64)
        pts_c = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], 1)
        pts_w = pts_c @ T[:3, :3].T + T[:3, 3]
        assert _inside_a_car(w, frame, pts_w).mean() > 0.98  # the new depth is the cars' surface
        assert np.all(depth[car] < np.where(depth_static[car] > 0, depth_static[car], np.inf))  # in front
        assert np.abs(rgb[car].astype(int) - rgb_static[car].astype(int)).mean() > 3.0
        covered.append(car)
    assert (covered[0] != covered[1]).sum() > 5  # it moved
    b0, b1 = w.vehicle_boxes(k), w.vehicle_boxes(k + 1)
    assert np.abs(b1[:, 3] - b0[:, 3]).max() > 0.3


def test_cars_keep_clear_of_the_camera_path_and_of_each_other(tour):
    T_mw = np.linalg.inv(tour.T_wm)
    cam_m = tour.poses_wc[:, :3, 3] @ T_mw[:3, :3].T + T_mw[:3, 3]
    cam = cKDTree(cam_m[:, :2])
    dirs = set()
    for k in range(0, tour.frames, 10):
        boxes = tour.vehicle_boxes(k)
        for x, y, yaw, _ in boxes:
            c, s = np.cos(yaw), np.sin(yaw)
            corners = [(x + a * c - b * s, y + a * s + b * c) for a in (-2.1, 0.0, 2.1) for b in (-0.9, 0.9)]
            assert cam.query(corners)[0].min() > 3.9
            dirs.add((round(c), round(s)))
        gaps = np.linalg.norm(boxes[:, None, :2] - boxes[None, :, :2], axis=2) + 1e3 * np.eye(len(boxes))
        assert gaps.min() > 4.5
    assert len(dirs) == 4  # along both axes, both ways
    moving = {i for k in range(0, tour.frames - 1, 5)
              for i in np.flatnonzero(np.abs(tour.vehicle_boxes(k + 1)[:, 3] - tour.vehicle_boxes(k)[:, 3]) > 0.2)}
    assert len(moving) >= 20
    speeds = {v.speed_mps for v in tour.plan.vehicles}
    assert len(speeds) == len(tour.plan.vehicles)  # each its own


# ------------------------------------------------------------------------------------------ exposure

def test_exposure_gain_varies_smoothly_with_steps(drive):
    g = drive.plan.gains
    assert g.shape == (500,) and g.min() >= 0.8 - 1e-9 and g.max() <= 1.25 + 1e-9
    assert np.std(g) > 0.02
    jumps = np.abs(np.diff(np.log(g)))
    assert (jumps > 0.07).sum() >= 1  # sudden steps of ~10% ...
    assert np.median(jumps) < 0.02  # ... in a smooth walk
    k = int(np.argmax(np.abs(g - 1.0)))
    rgb, depth = drive.render(k)
    rgb_1, depth_1 = drive.render_pose(drive.poses_wc[k])
    same = (np.abs(depth - depth_1) < 1e-6)[..., None] & (rgb_1 > 20) & (rgb_1 < 200)
    ratio = rgb[same].astype(float).sum() / rgb_1[same].astype(float).sum()
    assert abs(ratio - g[k]) < 0.02


# --------------------------------------------------------------------------------------------- files

def test_files_grey_images_and_world_json(tmp_path):
    seq = render_world("city", tmp_path, frames=3, seed=0, width=96, height=32)
    names = [f"{i:06d}.png" for i in range(3)]
    assert sorted(p.name for p in (seq / "image_0").iterdir()) == names
    for n in names:
        grey = cv2.imread(str(seq / "image_0" / n), cv2.IMREAD_UNCHANGED)
        rgb = cv2.imread(str(seq / "image_2" / n))[..., ::-1]
        assert grey.dtype == np.uint8 and grey.shape == (32, 96)
        np.testing.assert_array_equal(grey, cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY))
    info = json.loads((tmp_path / "world.json").read_text())
    gains = np.loadtxt(tmp_path / "exposure.txt")
    assert gains.shape == (3,) and info["exposure"]["file"] == "exposure.txt"
    assert info["layout"]["kind"] == "city_grid" and info["is_loop"] is False
    w = build_world("city", frames=3, seed=0, width=96, height=32)
    for k in range(3):
        np.testing.assert_allclose(vehicle_boxes_from_json(info, k), w.vehicle_boxes(k), atol=1e-9)
    kitti = pytest.importorskip("dinovo_slam.data.kitti")
    config = pytest.importorskip("dinovo_slam.config")
    frame = kitti.KittiSequence(tmp_path, config.DataConfig())[1]
    assert frame.image.shape == (32, 96, 3)
    assert np.all(frame.image[..., 0] == frame.image[..., 2])  # the grey camera
    np.testing.assert_allclose(frame.intrinsics.as_array(), w.intrinsics.as_array(), atol=1e-6)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_deterministic(tmp_path):
    args = dict(frames=2, width=64, height=20)
    render_world("city", tmp_path / "a", seed=0, **args)
    textures.standard_bank.cache_clear()
    render_world("city", tmp_path / "b", seed=0, **args)
    render_world("city", tmp_path / "c", seed=1, **args)
    a, b, c = _files(tmp_path / "a"), _files(tmp_path / "b"), _files(tmp_path / "c")
    assert len(a) == 2 * 3 + 5 and a == b
    assert a["world.json"] != c["world.json"] and a["sequences/00/image_2/000001.png"] != c[
        "sequences/00/image_2/000001.png"]


# ------------------------------------------------------------------------------------------- --size

def test_parse_size():
    assert parse_size("640x192") == (640, 192) and parse_size(" 96X32 ") == (96, 32)
    for bad in ("640", "640x", "x192", "axb", "640x192x3", "-640x192", "6.4x19", "4x4"):
        with pytest.raises(ValueError, match="WxH|too small"):
            parse_size(bad)


def _dinovo(*args, cwd: Path) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).parent / "dinovo"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "dinovo_slam.cli"]
    env = dict(os.environ, COLUMNS="200")
    return subprocess.run([*cmd, *map(str, args)], cwd=cwd, env=env, capture_output=True, text=True, timeout=120)


def test_cli_size(tmp_path):
    res = _dinovo("synth", "city", tmp_path / "bad", "--frames", "2", "--size", "64by20", cwd=tmp_path)
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--size" in lines[0] and "WxH" in lines[0], res.stderr
    assert not (tmp_path / "bad").exists()
    res = _dinovo("synth", "indoor_sweep", tmp_path / "ok", "--frames", "2", "--size", "40x30", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    img = cv2.imread(str(tmp_path / "ok" / "sequences" / "00" / "image_2" / "000000.png"))
    assert img.shape == (30, 40, 3)
    assert not (tmp_path / "ok" / "sequences" / "00" / "image_0").exists()  # grey only for the city
