"""ROS bags through the pure-Python `rosbags` library: ROS1 `.bag`, ROS2 bag folders (metadata.yaml),
`.mcap` / `.db3` files.

Images: `sensor_msgs/Image` (mono8, rgb8, bgr8, rgba8, bgra8, mono16, 8UC1, 8UC3, 16UC1) or
`sensor_msgs/CompressedImage` (png/jpeg) on `data.topic`, or on the bag's only image topic.
Calibration: `data.calib`, else the first `sensor_msgs/CameraInfo` in the image topic's namespace
(`/cam0/image_raw` and `/cam0/image_raw/compressed` -> `/cam0/*`), plumb_bob / rational_polynomial.
Timestamps: header stamps (the bag's receive time where a stamp is zero). Construction scans the
image topic once, reading only each message's header bytes; pixels are decoded when a frame is read.
Ground truth: `data.gt` only.
"""
from __future__ import annotations

import struct
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from ..config import DataConfig
from ..errors import DatasetError
from .base import Sequence
from .calib import Calibration, make_calibration
from .image_io import decode_image
from .registry import register_reader

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
# encoding -> (numpy dtype, channels, channel order)
ENCODINGS: dict[str, tuple[str, int, str]] = {
    "mono8": ("u1", 1, "grey"), "8UC1": ("u1", 1, "grey"),
    "rgb8": ("u1", 3, "rgb"), "bgr8": ("u1", 3, "bgr"), "8UC3": ("u1", 3, "bgr"),
    "rgba8": ("u1", 4, "rgb"), "bgra8": ("u1", 4, "bgr"),
    "mono16": ("u2", 1, "grey"), "16UC1": ("u2", 1, "grey"),
}


def is_bag(path: Path) -> bool:
    """A ROS1 .bag, a ROS2 .mcap/.db3 file, or a ROS2 bag folder (metadata.yaml)."""
    if path.is_file():
        return path.suffix.lower() in BAG_SUFFIXES
    meta = path / "metadata.yaml"
    if path.is_dir() and meta.is_file():
        try:
            return "rosbag2_bagfile_information" in meta.read_text(errors="replace")
        except OSError:
            return False
    return False


def namespace(topic: str) -> str:
    """`/cam0/image_raw` -> `/cam0`; `/cam0/image_raw/compressed` -> `/cam0`; `/image` -> ``."""
    parts = topic.rstrip("/").split("/")
    if len(parts) > 1 and parts[-1] in ("compressed", "theora", "compressedDepth"):
        parts = parts[:-1]
    return "/".join(parts[:-1])


def header_stamp_ns(raw: bytes | memoryview, ros2: bool) -> int:
    """The header stamp of a serialised message whose first field is std_msgs/Header, without deserialising.

    ROS1: uint32 seq, uint32 secs, uint32 nsecs. CDR: 4-byte encapsulation header (byte 1: 1 = little
    endian), then int32 sec, uint32 nanosec. Both put the stamp at byte offset 4.
    """
    order = ("<" if raw[1] & 1 else ">") if ros2 else "<"
    sec, nsec = struct.unpack_from(order + ("iI" if ros2 else "II"), raw, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


def image_from_msg(msg: Any, name: str) -> np.ndarray:
    """sensor_msgs/Image -> grey (HxW) or RGB (HxWx3) array, uint8 or uint16."""
    enc = str(msg.encoding)
    if enc not in ENCODINGS:
        raise DatasetError(f"{name}: image encoding {enc!r} not supported ({', '.join(ENCODINGS)})")
    kind, ch, order = ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(kind).itemsize
    data = np.asarray(msg.data, dtype=np.uint8).ravel()
    if step < w * ch * itemsize or data.size < h * step:
        raise DatasetError(f"{name}: {data.size} bytes of data for a {w}x{h} {enc} image with step {step}")
    rows = data[: h * step].reshape(h, step)[:, : w * ch * itemsize]
    dt = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    img = np.ascontiguousarray(rows).view(dt).reshape(h, w, ch).astype(np.dtype(kind).newbyteorder("="))
    if order == "bgr":
        img = img[:, :, [2, 1, 0]]
    img = img[:, :, :3] if ch == 4 else img
    return np.ascontiguousarray(img[:, :, 0] if ch == 1 else img)


def calibration_from_msg(msg: Any, source: str) -> Calibration | None:
    """sensor_msgs/CameraInfo (ROS1 K/D or ROS2 k/d fields) -> Calibration; None when K is all zero."""
    K = np.asarray(msg.k if hasattr(msg, "k") else msg.K, np.float64).reshape(3, 3)
    D = [float(x) for x in (msg.d if hasattr(msg, "d") else msg.D)]
    if not np.any(K):
        return None
    model = str(msg.distortion_model)
    if model not in ("", "plumb_bob", "rational_polynomial"):
        raise DatasetError(f"{source}: distortion model {model!r} not supported (plumb_bob, rational_polynomial)")
    D = D[:8]
    while len(D) and len(D) < 4:
        D.append(0.0)
    size = (int(msg.width), int(msg.height)) if msg.width and msg.height else None
    return make_calibration([K[0, 0], K[1, 1], K[0, 2], K[1, 2]] + D, source, size)


@register_reader("rosbag")
class RosbagSequence(Sequence):
    """Images of one topic of a ROS1 or ROS2 bag."""

    looks_for = "ROS bag: a .bag / .mcap / .db3 file, or a ROS2 bag folder with metadata.yaml"

    @classmethod
    def detect(cls, path: Path) -> bool:
        return is_bag(path)

    def __init__(self, path: str | Path, cfg: DataConfig) -> None:
        path = Path(path)
        if not path.exists():
            raise DatasetError(f"bag not found: {path}")
        super().__init__(path, cfg)
        self.name = path.stem if path.is_file() else path.name
        self.ros2 = path.suffix.lower() != ".bag"
        self._reader: Any = None
        with self._open() as reader:
            conns = self._image_connections(reader)
            self.topic = conns[0].topic
            self.msgtype = conns[0].msgtype
            names: list[str] = []
            stamps: list[int] = []
            self._bag_times: list[int] = []
            for k, (_, t_bag, raw) in enumerate(reader.messages(connections=conns)):
                try:
                    stamp = header_stamp_ns(raw, self.ros2)
                except (struct.error, IndexError):
                    raise DatasetError(f"{path}: message {k} on {self.topic} is truncated") from None
                stamps.append(stamp if stamp > 0 else t_bag)
                self._bag_times.append(t_bag)
                names.append(f"{self.topic}#{k}")
            calib = None if cfg.calib else self._camera_info(reader)
        if calib is None and not cfg.calib:
            raise DatasetError(f"{path}: no sensor_msgs/CameraInfo in namespace '{namespace(self.topic) or '/'}' "
                               f"of image topic {self.topic}; give data.calib=FILE")
        # rank of each message among those with the same receive time, for random access
        seen: dict[int, int] = {}
        self._rank: list[int] = []
        for t in self._bag_times:
            self._rank.append(seen.get(t, 0))
            seen[t] = self._rank[-1] + 1
        self._setup(names, np.asarray(stamps, np.int64) * 1e-9, calib)

    # ---- bag access ------------------------------------------------------------------------
    @contextmanager
    def _open(self) -> Iterator[Any]:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.rosbag1 import ReaderError as Reader1Error
        from rosbags.rosbag2 import ReaderError as Reader2Error
        from rosbags.typesys import Stores, get_typestore

        store = get_typestore(Stores.ROS2_HUMBLE if self.ros2 else Stores.ROS1_NOETIC)
        try:
            reader = AnyReader([self.path], default_typestore=store)
            reader.open()
        except (AnyReaderError, Reader1Error, Reader2Error, OSError, KeyError, ValueError) as exc:
            raise DatasetError(f"cannot open bag {self.path}: {exc}") from exc
        try:
            yield reader
        finally:
            reader.close()

    def _image_connections(self, reader: Any) -> list[Any]:
        images = [c for c in reader.connections if c.msgtype in (IMAGE, COMPRESSED)]
        topics = sorted({c.topic for c in images})
        if self.cfg.topic:
            chosen = [c for c in images if c.topic == self.cfg.topic]
            if not chosen:
                raise DatasetError(f"{self.path}: no image topic {self.cfg.topic!r} (image topics: "
                                   f"{', '.join(topics) or 'none'})")
            return chosen
        if len(topics) != 1:
            why = "no image topic" if not topics else f"several image topics ({', '.join(topics)}); set data.topic"
            raise DatasetError(f"{self.path}: {why}")
        return images

    def _camera_info(self, reader: Any) -> Calibration | None:
        ns = namespace(self.topic)
        infos = [c for c in reader.connections if c.msgtype == CAMERA_INFO and namespace(c.topic) == ns]
        if not infos:  # (an empty connection list would mean "all messages" to rosbags)
            return None
        for conn, _, raw in reader.messages(connections=infos):
            return calibration_from_msg(reader.deserialize(raw, conn.msgtype), f"{self.path}:{conn.topic}")
        return None

    def _decode(self, reader: Any, conn: Any, raw: bytes, k: int) -> np.ndarray:
        name = f"{self.path}:{self._raw_names[k]}"
        msg = reader.deserialize(raw, conn.msgtype)
        if conn.msgtype == COMPRESSED:
            return decode_image(bytes(msg.data), name)
        return image_from_msg(msg, name)

    def _source(self, k: int) -> str:
        return f"{self.path}:{self._raw_names[k]}"

    def _read_raw(self, k: int) -> np.ndarray:
        t = self._bag_times[k]
        with self._open() as reader:
            conns = [c for c in reader.connections if c.topic == self.topic]
            for j, (conn, _, raw) in enumerate(reader.messages(connections=conns, start=t, stop=t + 1)):
                if j == self._rank[k]:
                    return self._decode(reader, conn, raw, k)
        raise DatasetError(f"{self._source(k)}: message not found on re-reading the bag")

    def _iter_raw(self) -> Iterator[tuple[int, np.ndarray]]:
        self._probe = None
        sel = self._sel
        with self._open() as reader:
            conns = [c for c in reader.connections if c.topic == self.topic]
            i = 0
            for k, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
                if i >= len(sel):
                    break
                if k == sel[i]:
                    yield i, self._decode(reader, conn, raw, k)
                    i += 1
