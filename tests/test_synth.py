"""The synthetic worlds: exact geometry, determinism, closed loops, rich textures, the KITTI layout."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from dinovo_slam.synth import WORLDS, build_world, camera_path, load_world_frame_depth, render_world
from dinovo_slam.synth import textures


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


@pytest.fixture(scope="module")
def drive():
    return build_world("driving_loop", seed=0, width=320, height=96)


@pytest.fixture(scope="module")
def room():
    return build_world("indoor_sweep", seed=0, width=160, height=120)


@pytest.fixture(scope="module")
def alias():
    return build_world("aliasing", seed=0, width=160, height=48)


# ------------------------------------------------------------------------------------------ geometry

def _reproject(world, k: int, poses: np.ndarray | None = None):
    """Warp frame k into frame k+1 with the rendered depth and the ground-truth (or given) poses."""
    a, da = world.render(k)
    b, db = world.render(k + 1)
    K = world.intrinsics
    h, w = da.shape
    v, u = np.nonzero(da > 0)
    z = da[v, u].astype(np.float64)
    X = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], 1)
    poses = world.poses_wc if poses is None else poses
    T = np.linalg.inv(poses[k + 1]) @ poses[k]
    Y = X @ T[:3, :3].T + T[:3, 3]
    up = K.fx * Y[:, 0] / Y[:, 2] + K.cx
    vp = K.fy * Y[:, 1] / Y[:, 2] + K.cy
    ok = (Y[:, 2] > 0.1) & (up >= 0) & (up <= w - 1) & (vp >= 0) & (vp <= h - 1)
    mx, my = up[ok].astype(np.float32)[None], vp[ok].astype(np.float32)[None]
    grey_a = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY).astype(np.float32)
    grey_b = cv2.cvtColor(b, cv2.COLOR_RGB2GRAY).astype(np.float32)
    photo = np.abs(cv2.remap(grey_b, mx, my, cv2.INTER_LINEAR)[0] - grey_a[v[ok], u[ok]])
    # inverse depth is affine in the image on a plane, so its bilinear interpolation is exact there
    inv_b = np.where(db > 0, 1.0 / np.maximum(db, 1e-6), 0.0).astype(np.float32)
    ib = cv2.remap(inv_b, mx, my, cv2.INTER_LINEAR)[0]
    zb = np.where(ib > 0, 1.0 / np.maximum(ib, 1e-9), 0.0)
    zp = Y[ok, 2]
    return ok.mean(), photo, zb, zp


@pytest.mark.parametrize("which,k", [("drive", 20), ("drive", 333), ("room", 40), ("alias", 150)])
def test_depth_and_poses_reproject_consecutive_frames(which, k, request):
    world = request.getfixturevalue(which)
    inside, photo, zb, zp = _reproject(world, k)
    assert inside > 0.6  # consecutive frames overlap
    assert np.median(photo) < 4.0  # grey levels: the warped frame looks like the next one
    assert np.percentile(photo, 75) < 10.0
    tol = 0.03 + 0.002 * zp  # a few cm (plus float32 ray precision far away)
    occluded = (zb > 0) & (zb < zp - tol)
    visible = ~occluded
    agree = np.abs(zb - zp) < tol
    assert occluded.mean() < 0.15
    assert agree[visible].mean() > 0.9


def test_wrong_pose_breaks_the_reprojection(drive):
    """The check above has teeth: the same warp with a pose 20 cm off fails it."""
    k = 20
    good = _reproject(drive, k)
    shifted = drive.poses_wc.copy()
    shifted[k + 1, :3, 3] += shifted[k + 1, :3, 0] * 0.2
    bad = _reproject(drive, k, shifted)
    assert np.median(bad[1]) > np.median(good[1]) + 3.0
    tol = 0.03 + 0.002 * bad[3]
    assert (np.abs(bad[2] - bad[3]) < tol).mean() < 0.5


@pytest.mark.parametrize("which,frames", [("drive", (0, 150, 420)), ("room", (0, 100, 200))])
def test_known_world_points_project_onto_their_depth(which, frames, request):
    """Face centres of the world, projected with the GT pose and intrinsics, meet the rendered depth."""
    world = request.getfixturevalue(which)
    sc = world.scene
    K = world.intrinsics
    visible_total = 0
    for k in frames:
        _, depth = world.render(k)
        h, w = depth.shape
        T_cw = np.linalg.inv(world.poses_wc[k])
        P = sc.landmark_points @ T_cw[:3, :3].T + T_cw[:3, 3]
        N = sc.landmark_normals @ T_cw[:3, :3].T
        z = P[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K.fx * P[:, 0] / z + K.cx
            v = K.fy * P[:, 1] / z + K.cy
        ui, vi = np.round(u), np.round(v)
        ok = (z > 0.3) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        # the pixel centre's ray, cut with the face's plane
        ray = np.stack([(ui - K.cx) / K.fx, (vi - K.cy) / K.fy, np.ones_like(ui)], 1)
        denom = np.einsum("ij,ij->i", ray, N)
        with np.errstate(divide="ignore", invalid="ignore"):
            z_plane = np.einsum("ij,ij->i", P, N) / denom
        cos = np.abs(denom) / np.linalg.norm(ray, axis=1)
        miss = np.linalg.norm(ray * z_plane[:, None] - P, axis=1)  # where the ray meets the plane
        ok &= (cos > 0.25) & (miss < 0.8 * sc.landmark_radius) & (z_plane > 0.3) & (z_plane < 200.0)
        assert ok.sum() >= 4
        d = depth[vi[ok].astype(int), ui[ok].astype(int)]
        zp = z_plane[ok]
        tol = 0.01 + 0.001 * zp
        # the ray hits that face at z_plane, so nothing can be seen behind it ...
        assert np.all((d > 0) & (d <= zp + tol)), (d[d > zp + tol], zp[d > zp + tol])
        # ... and where nothing is in front, the depth is the face's own
        visible_total += int((np.abs(d - zp) < tol).sum())
    assert visible_total >= 12


def test_rays_follow_the_pinhole_convention(drive):
    """Pixel (u, v) looks along R_wc ((u - cx) / fx, (v - cy) / fy, 1): pixel centres at integers."""
    K, T = drive.intrinsics, drive.poses_wc[77]
    r = drive.scene.cast(T, K, drive.width, drive.height)
    u, v = np.meshgrid(np.arange(drive.width), np.arange(drive.height))
    d = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(u.shape)], -1).reshape(-1, 3)
    np.testing.assert_allclose(r["dirs"], d @ T[:3, :3].T, atol=1e-6)
    np.testing.assert_allclose(r["inv_len"], 1.0 / np.linalg.norm(d, axis=1), atol=1e-6)


def test_sky_is_a_textured_gradient_without_depth(drive):
    up = drive.poses_wc[0].copy()
    c, s = np.cos(np.radians(70)), np.sin(np.radians(70))
    up[:3, :3] = up[:3, :3] @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])  # pitch up by 70 degrees
    rgb, depth = drive.render_pose(up)
    sky = depth == 0
    assert sky.mean() > 0.3
    px = rgb[sky].astype(float)
    assert px[:, 2].mean() > px[:, 0].mean() + 20  # blue
    assert px.std(axis=0).mean() > 3.0  # not flat


def test_default_cameras():
    for world, size, f in (("driving_loop", (640, 192), 369.1), ("aliasing", (640, 192), 369.1),
                           ("indoor_sweep", (640, 480), 500.0)):
        w = build_world(world, frames=2)
        assert (w.width, w.height) == size
        assert abs(w.intrinsics.fx - f) < 0.1 and w.intrinsics.fy == w.intrinsics.fx
        assert (w.intrinsics.cx, w.intrinsics.cy) == ((size[0] - 1) / 2, (size[1] - 1) / 2)
    assert (build_world("driving_loop", frames=2, width=320).height) == 96


# ------------------------------------------------------------------------------------------ paths

@pytest.mark.parametrize("world", ["driving_loop", "aliasing"])
def test_street_loops_close_smoothly(world):
    poses = camera_path(world, 600, 0)
    assert poses.shape == (600, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    first, last = poses[0], poses[-1]
    assert np.linalg.norm(first[:3, 3] - last[:3, 3]) < 0.01
    assert rotation_angle_deg(first[:3, :3].T @ last[:3, :3]) < 1.0
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert 0.5 < steps.mean() < 1.0  # KITTI-like
    assert steps.min() > 0.25  # always driving, never a rotation in place
    assert steps.max() < 2.0 * np.median(steps)  # no jumps
    rot = [rotation_angle_deg(a[:3, :3].T @ b[:3, :3]) for a, b in zip(poses[:-1], poses[1:])]
    assert max(rot) < 4.0
    total_yaw = sum(rot)
    assert 330.0 < total_yaw < 420.0  # once around
    # world = first camera, which is nearly level: camera y (down) stays near gravity, height constant
    gravity = np.array(build_world(world, 600, 0).describe()["gravity_world"])
    assert gravity[1] > 0.999
    assert np.all(poses[:, :3, 1] @ gravity > 0.998)
    assert np.ptp(poses[:, :3, 3] @ gravity) < 0.15


def test_short_loops_shrink_the_world_not_the_frame_rate():
    poses = camera_path("driving_loop", 150, 0)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert 0.4 < steps.mean() < 1.0
    assert np.linalg.norm(poses[-1, :3, 3]) < 0.01


def test_indoor_sweep_is_handheld():
    poses = camera_path("indoor_sweep", 300, 0)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert 0.008 < steps.mean() < 0.02
    assert steps.max() < 0.03
    rot = [rotation_angle_deg(a[:3, :3].T @ b[:3, :3]) for a, b in zip(poses[:-1], poses[1:])]
    assert 0.05 < np.mean(rot) and max(rot) < 1.5


# ------------------------------------------------------------------------------------------ appearance

def _cell_gradient(img: np.ndarray, cell: int = 8) -> np.ndarray:
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    m = np.hypot(gx, gy)
    h, w = (m.shape[0] // cell) * cell, (m.shape[1] // cell) * cell
    return m[:h, :w].reshape(h // cell, cell, w // cell, cell).mean(axis=(1, 3))


@pytest.mark.parametrize("which", ["drive", "room", "alias"])
def test_textures_are_rich_everywhere(which, request):
    world = request.getfixturevalue(which)
    for k in (0, world.frames // 3, 2 * world.frames // 3):
        rgb, depth = world.render(k)
        assert rgb.dtype == np.uint8 and rgb.shape == (world.height, world.width, 3)
        cells = _cell_gradient(rgb)
        assert (cells > 1.5).mean() > 0.85, (k, (cells > 1.5).mean())  # grey levels per pixel, 8x8 cells
        assert np.median(cells) > 4.0
        assert rgb.std() > 25.0
        assert (depth > 0).mean() > 0.6


def test_aliasing_world_repeats_every_quarter_loop(alias):
    """Different places look alike: the pose turned by 90 degrees about the loop's centre sees nearly
    the same image (only the distant skyline differs)."""
    Rz = np.eye(4)
    Rz[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    same = []
    for k in (30, 100):
        T_mc = np.linalg.inv(alias.T_wm) @ alias.poses_wc[k]
        T_other = alias.T_wm @ Rz @ T_mc
        a, da = alias.render_pose(alias.poses_wc[k])
        b, db = alias.render_pose(T_other)
        assert np.linalg.norm(T_other[:3, 3] - alias.poses_wc[k][:3, 3]) > 50.0  # another street
        diff = np.abs(a.astype(np.int16) - b.astype(np.int16)).max(axis=2)
        same.append((diff <= 3).mean())
        near = (da > 0) & (da < 40.0)
        assert (np.abs(da[near] - db[near]) < 0.02).mean() > 0.98  # the same street geometry
    assert min(same) > 0.7


# ------------------------------------------------------------------------------------------ files

def test_unknown_world_names_the_worlds(tmp_path):
    with pytest.raises(ValueError) as exc:
        render_world("moon_base", tmp_path)
    for name in WORLDS:
        assert name in str(exc.value)


def test_depth_loader_rejects_other_images(tmp_path):
    from dinovo_slam.errors import DatasetError

    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(DatasetError):
        load_world_frame_depth(tmp_path / "rgb.png")
    with pytest.raises(DatasetError):
        load_world_frame_depth(tmp_path / "missing.png")


def test_kitti_layout(tmp_path):
    calls = []
    seq = render_world("driving_loop", tmp_path, frames=5, seed=0, width=160, height=48,
                       progress=lambda i, n: calls.append((i, n)))
    assert seq == tmp_path / "sequences" / "00"
    assert calls == [(i, 5) for i in range(1, 6)]
    names = sorted(p.name for p in (seq / "image_2").iterdir())
    assert names == [f"{i:06d}.png" for i in range(5)]
    assert sorted(p.name for p in (seq / "depth").iterdir()) == names
    img = cv2.imread(str(seq / "image_2" / names[0]), cv2.IMREAD_UNCHANGED)
    assert img.shape == (48, 160, 3) and img.dtype == np.uint8
    raw = cv2.imread(str(seq / "depth" / names[0]), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (48, 160)
    calib = (seq / "calib.txt").read_text().splitlines()
    assert [line.split()[0] for line in calib] == ["P0:", "P1:", "P2:", "P3:"]
    world = build_world("driving_loop", frames=5, seed=0, width=160, height=48)
    K = world.intrinsics
    for line in calib:
        P = np.array([float(x) for x in line.split()[1:]]).reshape(3, 4)
        np.testing.assert_allclose(P, np.hstack([K.matrix(), np.zeros((3, 1))]))
    assert abs(K.fx - 0.5767 * 160) < 0.1 and K.fx == K.fy
    times = [float(x) for x in (seq / "times.txt").read_text().split()]
    np.testing.assert_allclose(times, np.arange(5) * 0.1)
    rows = (tmp_path / "poses" / "00.txt").read_text().splitlines()
    assert len(rows) == 5
    poses = np.array([[float(x) for x in r.split()] for r in rows]).reshape(5, 3, 4)
    np.testing.assert_allclose(poses, world.poses_wc[:, :3, :], atol=1e-8)
    info = json.loads((tmp_path / "world.json").read_text())
    assert info["name"] == "driving_loop" and info["seed"] == 0 and info["frames"] == 5
    assert info["is_loop"] is True
    assert info["intrinsics"] == {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy}
    assert abs(info["path_length_m"] - world.path_length_m) < 1e-3
    # the depth PNG is the rendered depth to 1/256 m
    rgb, depth = world.render(3)
    loaded = load_world_frame_depth(seq / "depth" / "000003.png")
    assert loaded.dtype == np.float32
    np.testing.assert_allclose(loaded, depth, atol=0.5 / 256 + 1e-6)
    np.testing.assert_array_equal(cv2.imread(str(seq / "image_2" / "000003.png"))[..., ::-1], rgb)
    # rendering fewer frames into the same folder removes the stale ones
    render_world("driving_loop", tmp_path, frames=3, seed=0, width=160, height=48)
    assert len(list((seq / "image_2").iterdir())) == 3
    assert len((seq / "times.txt").read_text().splitlines()) == 3


def test_kitti_reader_reads_it(tmp_path):
    kitti = pytest.importorskip("dinovo_slam.data.kitti")
    config = pytest.importorskip("dinovo_slam.config")
    render_world("indoor_sweep", tmp_path, frames=3, seed=0, width=64, height=48)
    seq = kitti.KittiSequence(tmp_path, config.DataConfig())
    assert len(seq) == 3
    frame = seq[1]
    assert frame.image.shape == (48, 64, 3)
    assert abs(frame.intrinsics.fx - 50.0) < 1e-6
    gt = build_world("indoor_sweep", frames=3, seed=0, width=64, height=48)
    np.testing.assert_allclose(frame.pose_wc, gt.poses_wc[1], atol=1e-8)
    assert frame.depth is not None and frame.depth.shape == (48, 64)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_deterministic_by_seed(tmp_path):
    args = dict(frames=3, width=96, height=32)
    render_world("driving_loop", tmp_path / "a", seed=0, **args)
    textures.standard_bank.cache_clear()  # the textures are drawn again, not reused
    render_world("driving_loop", tmp_path / "b", seed=0, **args)
    render_world("driving_loop", tmp_path / "c", seed=1, **args)
    a, b, c = _files(tmp_path / "a"), _files(tmp_path / "b"), _files(tmp_path / "c")
    assert len(a) == 3 * 2 + 4 and a == b
    assert a.keys() == c.keys()
    for k in a:
        if k.endswith(".png") or k.endswith("00.txt") or k.endswith("world.json"):
            assert a[k] != c[k], k
    # the textures themselves differ with the seed, not just the layout
    t0, t1 = textures.standard_bank(0), textures.standard_bank(1)
    i = t0.index("facade0")
    assert np.abs(t0._tiles[i] - t1._tiles[i]).mean() > 0.02
