"""KITTI (synthetic layout with depth), TUM, TartanAir and image-folder readers on small files in tmp_path."""
from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest

from dinovo_slam.config import DataConfig
from dinovo_slam.data import READERS, Sequence, detect_reader, open_sequence, register_reader
from dinovo_slam.data.poses import quat_to_matrix
from dinovo_slam.data.tartanair import ned_to_cam

W, H = 64, 48


def pattern(i: int, colour: bool = True) -> np.ndarray:
    """A distinct RGB (or grey) test image for frame i."""
    yy, xx = np.mgrid[0:H, 0:W]
    r = (xx * 3 + i * 17) % 256
    g = (yy * 5 + i * 29) % 256
    b = np.full_like(xx, (i * 41) % 256)
    img = np.stack([r, g, b], axis=2).astype(np.uint8)
    return img if colour else img[:, :, 0].copy()


def write_rgb(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img[:, :, ::-1] if img.ndim == 3 else img)


def write_kitti(root: Path, n: int = 5, depth: bool = True, poses: int | None = None) -> Path:
    seq = root / "sequences" / "07"
    for i in range(n):
        write_rgb(seq / "image_0" / f"{i:06d}.png", pattern(i, colour=False))
        if depth:
            d = np.full((H, W), (i + 1) * 256, np.uint16)
            d[0, 0] = 0
            write_rgb(seq / "depth" / f"{i:06d}.png", d)
    (seq / "calib.txt").write_text("P0: 100 0 31.5 0 0 110 23.5 0 0 0 1 0\nP1: 100 0 31.5 -50 0 110 23.5 0 0 0 1 0\n")
    (seq / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(n)))
    (root / "poses").mkdir(exist_ok=True)
    lines = []
    for i in range(n if poses is None else poses):
        T = np.eye(4)[:3]
        T[2, 3] = 0.5 * i
        lines.append(" ".join(f"{x:.6e}" for x in T.ravel()))
    (root / "poses" / "07.txt").write_text("\n".join(lines) + "\n")
    return seq


def test_kitti_synthetic_layout_with_depth(tmp_path: Path) -> None:
    seq_dir = write_kitti(tmp_path)
    seq = open_sequence(tmp_path, DataConfig(multiple=16))
    assert seq.reader_name == "kitti" and seq.name == "07" and len(seq) == 5
    assert seq.intrinsics.as_array().tolist() == [100.0, 110.0, 31.5, 23.5]  # 64x48 already a multiple of 16
    np.testing.assert_allclose(seq.timestamps, 0.1 * np.arange(5))
    f = seq[3]
    np.testing.assert_array_equal(f.image, np.repeat(pattern(3, colour=False)[:, :, None], 3, axis=2))
    assert f.depth.dtype == np.float32 and f.depth.shape == (H, W)
    assert f.depth[0, 0] == 0.0 and f.depth[10, 10] == pytest.approx(4.0)
    assert f.pose_wc[2, 3] == pytest.approx(1.5)
    # image_2 selected explicitly but absent
    with pytest.raises(Exception, match="image_2"):
        open_sequence(seq_dir, DataConfig(camera="image_2"))
    # a depth file missing for one frame -> depth None there
    (seq_dir / "depth" / "000001.png").unlink()
    assert seq[1].depth is None and seq[2].depth is not None


def test_tum_layout(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg3_long_office"
    times = [1305031102.175304, 1305031102.211214, 1305031102.243211, 1305031102.275326]
    lines = ["# color images", "# file: 'rgbd_dataset_freiburg3.bag'", "# timestamp filename"]
    for i, t in enumerate(times):
        write_rgb(root / "rgb" / f"{t:.6f}.png", pattern(i))
        lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    # GT at other times: frames 0..2 have a pose within 10 ms, frame 3 does not
    gt = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    s = np.sin(np.pi / 4)
    for j, t in enumerate([times[0] - 0.004, times[1] + 0.003, times[2] + 0.008, times[3] - 0.02]):
        gt.append(f"{t:.4f} {j} 2.0 3.0 0 0 {s:.9f} {s:.9f}")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")

    seq = open_sequence(root, DataConfig())
    assert seq.reader_name == "tum" and seq.camera == "fr3" and len(seq) == 4
    assert seq.name == "rgbd_dataset_freiburg3_long_office"
    np.testing.assert_allclose(seq.timestamps, times)
    assert seq.intrinsics.as_array().tolist() == [535.4, 539.2, 320.1, 247.6]
    frames = list(seq)
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(f.image, pattern(i))  # fr3: no distortion, 64x48 is a multiple of 8
    assert [f.pose_wc is not None for f in frames] == [True, True, True, False]
    np.testing.assert_allclose(frames[1].pose_wc[:3, 3], [1, 2, 3])
    np.testing.assert_allclose(frames[1].pose_wc[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-9)
    assert seq.ground_truth()[0].shape == (4,)

    # fr1/fr2 come with distortion; tum_camera overrides the name
    fr2 = open_sequence(root, DataConfig(tum_camera="fr2"))
    assert fr2.intrinsics.as_array().tolist() == [520.9, 521.0, 325.1, 249.7]
    np.testing.assert_allclose(fr2.calibration.distortion, [0.2312, -0.7849, -0.0033, -0.0001, 0.9172])
    other = tmp_path / "mydesk"
    root.rename(other)
    assert open_sequence(other, DataConfig()).camera == "fr1"


def test_tartanair_layout(tmp_path: Path) -> None:
    root = tmp_path / "P001"
    poses_ned = np.array([
        [0, 0, 0, 0, 0, 0, 1],
        [1.0, 2.0, 3.0, 0, 0, 0, 1],  # 1 m forward, 2 right, 3 down
        [0.5, -1.0, 0.25, 0, 0, np.sin(0.3), np.cos(0.3)],  # yaw 0.6 rad about NED down
    ])
    for i in range(3):
        img = np.zeros((480, 640, 3), np.uint8)
        img[:, :, 1] = i * 50
        img[100 + i, 200] = 255
        write_rgb(root / "image_left" / f"{i:06d}_left.png", img)
        (root / "depth_left").mkdir(exist_ok=True)
        np.save(root / "depth_left" / f"{i:06d}_left_depth.npy", np.full((480, 640), 2.0 + i, np.float32))
    np.savetxt(root / "pose_left.txt", poses_ned)

    seq = open_sequence(root, DataConfig())
    assert seq.reader_name == "tartanair" and seq.name == "P001" and len(seq) == 3
    assert seq.intrinsics.as_array().tolist() == [320.0, 320.0, 320.0, 240.0]
    np.testing.assert_array_equal(seq.timestamps, [0.0, 1.0, 2.0])
    f = seq[2]
    assert f.image[102, 200].tolist() == [255, 255, 255] and f.image[0, 0, 1] == 100
    assert f.depth.shape == (480, 640) and f.depth[5, 5] == pytest.approx(4.0)
    # NED -> camera: translation (forward, right, down) -> (x right, y down, z forward)
    np.testing.assert_allclose(seq[1].pose_wc[:3, 3], [2.0, 3.0, 1.0])
    # same as DPVO/DROID: permute [tx ty tz qx qy qz qw] columns with [1, 2, 0, 4, 5, 3, 6]
    p = poses_ned[2][[1, 2, 0, 4, 5, 3, 6]]
    np.testing.assert_allclose(f.pose_wc[:3, :3], quat_to_matrix(*p[3:]), atol=1e-12)
    np.testing.assert_allclose(f.pose_wc[:3, 3], p[:3])
    assert f.pose_wc[1, 1] == pytest.approx(1.0)  # a yaw in NED is a rotation about the camera's y (down)
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(ned_to_cam(T)[:3, 3], [2, 3, 1])


def test_image_folder(tmp_path: Path) -> None:
    names = ["img1.png", "img2.jpg", "img10.png"]  # natural order: 1, 2, 10
    for i, n in enumerate(names):
        img = np.full((H, W, 3), (40 * i, 10, 200), np.uint8)
        write_rgb(tmp_path / n, img)
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "calib.txt").write_text("# fx fy cx cy\n50 51 31.5 23.5\n")
    (tmp_path / "times.txt").write_text("10.0\n10.5\n11.0\n")
    (tmp_path / "groundtruth.txt").write_text("10.5 1 2 3 0 0 0 1\n11.005 4 5 6 0 0 0 1\n")
    seq = open_sequence(tmp_path, DataConfig())
    assert seq.reader_name == "folder" and seq.name == tmp_path.name and len(seq) == 3
    assert seq.frame_names == names
    np.testing.assert_array_equal(seq.timestamps, [10.0, 10.5, 11.0])
    assert seq.intrinsics.as_array().tolist() == [50, 51, 31.5, 23.5]
    frames = list(seq)
    assert [int(f.image[5, 5, 0]) for f in frames[::2]] == [0, 80]  # png exact
    assert abs(int(frames[1].image[5, 5, 0]) - 40) <= 3 and abs(int(frames[1].image[5, 5, 2]) - 200) <= 3  # jpg
    assert frames[0].pose_wc is None
    np.testing.assert_allclose(frames[2].pose_wc[:3, 3], [4, 5, 6])
    # no times.txt: index / fps; data.calib replaces calib.txt
    (tmp_path / "times.txt").unlink()
    calib = tmp_path / "other.txt"
    calib.write_text("60 60 32 24 0.1 0.01 0 0\n")
    seq = open_sequence(tmp_path, DataConfig(fps=4.0, calib=str(calib)))
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.25, 0.5])
    assert seq.intrinsics.fx == 60 and seq.calibration.distorted


def test_registry_and_detection(tmp_path: Path) -> None:
    assert list(READERS) == ["kitti", "tum", "euroc", "tartanair", "rosbag", "video", "folder"]
    write_kitti(tmp_path / "k")
    assert detect_reader(tmp_path / "k") == "kitti"
    assert detect_reader(tmp_path / "k" / "sequences" / "07") == "kitti"
    assert detect_reader(tmp_path / "k" / "sequences") == "kitti"

    @register_reader("dummy_test")
    class Dummy(Sequence):
        looks_for = "a *.dummy file"

        @classmethod
        def detect(cls, path: Path) -> bool:
            return path.suffix == ".dummy"

    try:
        assert READERS["dummy_test"] is Dummy and Dummy.reader_name == "dummy_test"
        assert detect_reader(tmp_path / "x.dummy") == "dummy_test"
    finally:
        READERS.pop("dummy_test")


def test_lazy_reading(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_kitti(tmp_path, n=12)
    calls: list[str] = []
    real = cv2.imread

    def counting(path: str, *args: int) -> np.ndarray:
        calls.append(path)
        return real(path, *args)

    monkeypatch.setattr(cv2, "imread", counting)
    seq = open_sequence(tmp_path, DataConfig(stride=2))
    assert len(seq) == 6 and seq.timestamps.shape == (6,) and seq.ground_truth() is not None
    assert seq.frame_names[1] == "000002.png"
    assert calls == []  # constructing, len, timestamps, names and ground truth read no image
    it = iter(seq)
    assert calls == []  # generators are lazy
    first = list(itertools.islice(it, 2))
    assert [Path(c).name for c in calls] == ["000000.png", "000000.png", "000002.png", "000002.png"]  # image+depth
    assert first[1].index == 1
    _ = seq.intrinsics  # already known: no extra read
    assert len(calls) == 4

    # intrinsics before any frame: reads the first image once (for its size) and reuses it
    calls.clear()
    seq = open_sequence(tmp_path, DataConfig(start=3))
    assert seq.intrinsics.fx == 100.0 and [Path(c).name for c in calls] == ["000003.png"]
    assert seq[0].index == 0 and [Path(c).name for c in calls] == ["000003.png", "000003.png"]  # + depth


def write_euroc(root: Path, n: int = 4) -> Path:
    cam = root / "mav0" / "cam0"
    (cam / "data").mkdir(parents=True)
    ns = [1403715273262142976 + i * 50_000_000 for i in range(n)]
    rows = ["#timestamp [ns],filename"]
    for i, t in enumerate(ns):
        write_rgb(cam / "data" / f"{t}.png", pattern(i, colour=False))
        rows.append(f"{t},{t}.png")
    (cam / "data.csv").write_text("\n".join(rows) + "\n")
    (cam / "sensor.yaml").write_text(
        "%YAML:1.0\nsensor_type: camera\nT_BS:\n  cols: 4\n  rows: 4\n"
        "  data: [0.0, -1.0, 0.0, 0.1, 1.0, 0.0, 0.0, 0.2, 0.0, 0.0, 1.0, 0.3, 0.0, 0.0, 0.0, 1.0]\n"
        "rate_hz: 20\nresolution: [64, 48]\ncamera_model: pinhole\n"
        "intrinsics: [60.0, 61.0, 31.5, 23.5] #fu, fv, cu, cv\n"
        "distortion_model: radial-tangential\ndistortion_coefficients: [0.0, 0.0, 0.0, 0.0]\n")
    return root


def test_euroc_body_frame_ground_truth(tmp_path: Path) -> None:
    root = write_euroc(tmp_path / "MH_01_easy")
    gt_dir = root / "mav0" / "state_groundtruth_estimate0"
    gt_dir.mkdir()
    t1 = 1403715273262142976 + 50_000_000 + 2_000_000  # 2 ms after frame 1
    gt_dir.joinpath("data.csv").write_text(
        "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], v...\n"
        f"{t1},1.0,2.0,3.0,1.0,0.0,0.0,0.0,0,0,0,0,0,0,0,0,0\n")
    seq = open_sequence(root / "mav0", DataConfig())
    assert seq.reader_name == "euroc" and seq.name == "MH_01_easy" and len(seq) == 4
    assert seq.intrinsics.as_array().tolist() == [60.0, 61.0, 31.5, 23.5] and not seq.calibration.distorted
    T_BS = np.array([[0, -1, 0, 0.1], [1, 0, 0, 0.2], [0, 0, 1, 0.3], [0, 0, 0, 1]], float)
    T_wb = np.eye(4)
    T_wb[:3, 3] = [1, 2, 3]
    assert [f.pose_wc is not None for f in seq] == [False, True, False, False]
    np.testing.assert_allclose(seq[1].pose_wc, T_wb @ T_BS)
    np.testing.assert_array_equal(seq[2].image[:, :, 0], pattern(2, colour=False))
    # data.gt (TUM format, camera frame) wins over the dataset's own
    tum_gt = tmp_path / "gt.txt"
    tum_gt.write_text(f"{seq.timestamps[3]:.9f} 7 8 9 0 0 0 1\n")
    seq = open_sequence(root, DataConfig(gt=str(tum_gt)))
    assert [f.pose_wc is not None for f in seq] == [False, False, False, True]
    np.testing.assert_allclose(seq.ground_truth()[1][0][:3, 3], [7, 8, 9])
