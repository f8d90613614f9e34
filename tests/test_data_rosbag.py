"""ROS1 and ROS2 bags written with rosbags' writers and typestore serialisation, read back."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dinovo_slam.config import DataConfig
from dinovo_slam.data import open_sequence
from dinovo_slam.data import rosbag as rosbag_mod
from dinovo_slam.data.rosbag import RosbagSequence, namespace
from dinovo_slam.errors import DatasetError

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

W, H = 32, 24
T0 = 1_700_000_000_000_000_000  # ns
DT = 50_000_000  # 20 Hz
K = [100.0, 0.0, 15.5, 0.0, 101.0, 11.5, 0.0, 0.0, 1.0]
D = [-0.1, 0.01, 0.001, -0.001, 0.0]


def frame(i: int) -> np.ndarray:
    """RGB test image i: red = column ramp, green = 10 i, blue = 200."""
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = np.arange(W, dtype=np.uint8)[None, :] * 5
    img[..., 1] = 10 * i
    img[..., 2] = 200
    return img


class Msgs:
    """Message builders for one typestore (ROS1 noetic or ROS2 humble)."""

    def __init__(self, ros2: bool) -> None:
        self.ros2 = ros2
        self.ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
        self.T = self.ts.types

    def header(self, t_ns: int, i: int = 0):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)
        if self.ros2:
            return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id="cam")
        return self.T["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id="cam")

    def image(self, t_ns: int, img: np.ndarray, encoding: str, pad: int = 0):
        ch = 1 if img.ndim == 2 else img.shape[2]
        rowbytes = img.shape[1] * ch * img.dtype.itemsize
        rows = img.reshape(img.shape[0], rowbytes // img.dtype.itemsize).view(np.uint8).reshape(img.shape[0], rowbytes)
        data = np.concatenate([rows, np.zeros((img.shape[0], pad), np.uint8)], axis=1).ravel()
        return self.T["sensor_msgs/msg/Image"](header=self.header(t_ns), height=img.shape[0], width=img.shape[1],
                                              encoding=encoding, is_bigendian=0, step=rowbytes + pad, data=data)

    def compressed(self, t_ns: int, img: np.ndarray):
        ok, buf = cv2.imencode(".png", img[:, :, ::-1])
        assert ok
        return self.T["sensor_msgs/msg/CompressedImage"](header=self.header(t_ns), format="png",
                                                        data=buf.ravel().astype(np.uint8))

    def camera_info(self, t_ns: int, k: list[float], d: list[float]):
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        arrays = {"d": np.array(d), "k": np.array(k), "r": np.eye(3).ravel(),
                  "p": np.array(k[:3] + [0] + k[3:6] + [0] + k[6:] + [0], float)}
        if not self.ros2:
            arrays = {key.upper(): v for key, v in arrays.items()}
        return self.T["sensor_msgs/msg/CameraInfo"](header=self.header(t_ns), height=H, width=W,
                                                   distortion_model="plumb_bob", binning_x=0, binning_y=0,
                                                   roi=roi, **arrays)

    def serialize(self, msg, typename: str) -> bytes:
        return self.ts.serialize_cdr(msg, typename) if self.ros2 else self.ts.serialize_ros1(msg, typename)


IMG, CIMG, INFO = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo"


def write_bag(writer, m: Msgs, n: int = 4) -> None:
    """/cam0: bgr8 Image (rows padded) + CameraInfo; /cam1: mono16 Image + CameraInfo (no distortion);
    /cam2: CompressedImage png, no CameraInfo. Bag times lag header stamps by 5 ms."""
    with writer:
        c0 = writer.add_connection("/cam0/image_raw", IMG, typestore=m.ts)
        i0 = writer.add_connection("/cam0/camera_info", INFO, typestore=m.ts)
        c1 = writer.add_connection("/cam1/image_raw", IMG, typestore=m.ts)
        i1 = writer.add_connection("/cam1/camera_info", INFO, typestore=m.ts)
        c2 = writer.add_connection("/cam2/image/compressed", CIMG, typestore=m.ts)
        for i in range(n):
            t = T0 + i * DT
            recv = t + 5_000_000
            writer.write(i0, recv, m.serialize(m.camera_info(t, K, D), INFO))
            writer.write(i1, recv, m.serialize(m.camera_info(t, K, [0.0] * 5), INFO))
            writer.write(c0, recv, m.serialize(m.image(t, frame(i)[:, :, ::-1].copy(), "bgr8", pad=4), IMG))
            mono16 = (frame(i)[:, :, 0].astype(np.uint16) * 257)
            writer.write(c1, recv, m.serialize(m.image(t, mono16, "mono16"), IMG))
            writer.write(c2, recv, m.serialize(m.compressed(t, frame(i)), CIMG))


@pytest.fixture(params=["ros1", "ros2_sqlite3", "ros2_mcap"])
def bag(request: pytest.FixtureRequest, tmp_path: Path) -> Path:
    if request.param == "ros1":
        path = tmp_path / "drive.bag"
        write_bag(Writer1(path), Msgs(ros2=False))
    else:
        plugin = StoragePlugin.MCAP if request.param == "ros2_mcap" else StoragePlugin.SQLITE3
        path = tmp_path / "drive"
        write_bag(Writer2(path, version=9, storage_plugin=plugin), Msgs(ros2=True))
    return path


def test_bag_image_topic_with_camera_info(bag: Path) -> None:
    with pytest.raises(DatasetError, match="several image topics"):
        open_sequence(bag, DataConfig())
    seq = open_sequence(bag, DataConfig(topic="/cam0/image_raw"))
    assert isinstance(seq, RosbagSequence) and seq.name == "drive" and len(seq) == 4
    np.testing.assert_allclose(seq.timestamps, (T0 + DT * np.arange(4)) * 1e-9)  # header stamps, not bag times
    assert seq.intrinsics.as_array().tolist() == [100.0, 101.0, 15.5, 11.5]
    np.testing.assert_allclose(seq.calibration.distortion, D)
    assert seq.frame_names[2] == "/cam0/image_raw#2"
    if bag.is_dir():  # the storage file itself (.db3 / .mcap) is a bag too
        storage = next(f for f in bag.iterdir() if f.suffix in (".db3", ".mcap"))
        assert len(open_sequence(storage, DataConfig(topic="/cam0/image_raw"))) == 4
    # distortion applied: compare with OpenCV's undistortion of the original image
    f = seq[1]
    ref = cv2.undistort(frame(1), np.array(K).reshape(3, 3), np.array(D))
    assert f.image.shape == (H, W, 3)
    assert np.abs(f.image[4:-4, 4:-4].astype(int) - ref[4:-4, 4:-4]).max() <= 1


def test_bag_mono16_and_compressed(bag: Path, tmp_path: Path) -> None:
    seq = open_sequence(bag, DataConfig(topic="/cam1/image_raw", start=1))
    assert len(seq) == 3 and not seq.calibration.distorted
    frames = list(seq)
    np.testing.assert_array_equal(frames[0].image[:, :, 1], frame(1)[:, :, 0])  # grey replicated, 16 -> 8 bit
    assert frames[2].timestamp == pytest.approx((T0 + 3 * DT) * 1e-9)

    with pytest.raises(DatasetError, match="CameraInfo"):
        open_sequence(bag, DataConfig(topic="/cam2/image/compressed"))
    calib = tmp_path / "cam2.txt"
    calib.write_text("90 90 15.5 11.5\n")
    seq = open_sequence(bag, DataConfig(topic="/cam2/image/compressed", calib=str(calib)))
    assert seq.intrinsics.fx == 90 and len(seq) == 4
    for i, f in enumerate(seq):
        np.testing.assert_array_equal(f.image, frame(i))
    np.testing.assert_array_equal(seq[3].image, frame(3))


def test_bag_rgb8_mono8_single_topic(tmp_path: Path) -> None:
    """A ROS2 bag with one rgb8 topic (auto-selected) and a ROS1 bag with mono8, detected automatically."""
    m2, m1 = Msgs(ros2=True), Msgs(ros2=False)
    p2 = tmp_path / "rgb_bag"
    with Writer2(p2, version=9) as w:
        c = w.add_connection("/camera/color/image_raw", IMG, typestore=m2.ts)
        ci = w.add_connection("/camera/color/camera_info", INFO, typestore=m2.ts)
        w.write(ci, T0, m2.serialize(m2.camera_info(T0, K, D), INFO))
        for i in range(3):
            w.write(c, T0 + i * DT, m2.serialize(m2.image(T0 + i * DT, frame(i), "rgb8"), IMG))
    seq = open_sequence(p2, DataConfig(calib=None))
    assert seq.reader_name == "rosbag" and seq.topic == "/camera/color/image_raw" and len(seq) == 3
    p1 = tmp_path / "mono.bag"
    with Writer1(p1) as w:
        c = w.add_connection("/cam/image", IMG, typestore=m1.ts)
        ci = w.add_connection("/cam/camera_info", INFO, typestore=m1.ts)
        w.write(ci, T0, m1.serialize(m1.camera_info(T0, K, [0.0] * 5), INFO))
        for i in range(3):
            w.write(c, T0 + i * DT, m1.serialize(m1.image(T0 + i * DT, frame(i)[:, :, 1].copy(), "mono8"), IMG))
    seq = open_sequence(p1, DataConfig())
    assert seq.name == "mono" and [int(f.image[0, 0, 2]) for f in seq] == [0, 10, 20]


def test_namespace() -> None:
    assert namespace("/cam0/image_raw") == "/cam0"
    assert namespace("/cam0/image_raw/compressed") == "/cam0"
    assert namespace("/cam0/camera_info") == "/cam0"
    assert namespace("/image") == ""


def test_bag_construction_decodes_no_image(bag: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    decoded: list[str] = []
    real = rosbag_mod.image_from_msg

    def counting(msg, name: str) -> np.ndarray:
        decoded.append(name)
        return real(msg, name)

    monkeypatch.setattr(rosbag_mod, "image_from_msg", counting)
    seq = open_sequence(bag, DataConfig(topic="/cam0/image_raw", stride=2))
    assert len(seq) == 2 and seq.timestamps.shape == (2,) and decoded == []
    frames = list(seq)
    assert len(frames) == 2 and [n.rsplit("#", 1)[1] for n in decoded] == ["0", "2"]
