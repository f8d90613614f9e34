"""Video files (written with cv2.VideoWriter) and live cameras (a fake capture)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dinovo_slam.config import DataConfig
from dinovo_slam.data import open_sequence
from dinovo_slam.data import video as video_mod
from dinovo_slam.data.video import CameraSequence, VideoSequence, camera_index
from dinovo_slam.errors import DatasetError

W, H, N, FPS = 64, 48, 6, 10.0


def grey(i: int) -> int:
    return 30 + 35 * i


@pytest.fixture
def clip(tmp_path: Path) -> tuple[Path, Path]:
    path = tmp_path / "walk.avi"
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    assert wr.isOpened()
    for i in range(N):
        wr.write(np.full((H, W, 3), grey(i), np.uint8))
    wr.release()
    calib = tmp_path / "calib.txt"
    calib.write_text("60 60 31.5 23.5\n")
    return path, calib


def test_video_file(clip: tuple[Path, Path]) -> None:
    path, calib = clip
    seq = open_sequence(path, DataConfig(calib=str(calib)))
    assert isinstance(seq, VideoSequence) and seq.reader_name == "video" and not seq.live
    assert seq.name == "walk" and len(seq) == N
    np.testing.assert_allclose(seq.timestamps, np.arange(N) / FPS)
    assert seq.intrinsics.as_array().tolist() == [60, 60, 31.5, 23.5]
    frames = list(seq)
    assert [f.index for f in frames] == list(range(N))
    for i, f in enumerate(frames):
        assert f.image.shape == (H, W, 3) and abs(float(f.image.mean()) - grey(i)) < 3
    assert abs(float(seq[4].image.mean()) - grey(4)) < 3  # random access seeks
    sub = open_sequence(path, DataConfig(calib=str(calib), start=1, stride=2))
    assert len(sub) == 3
    np.testing.assert_allclose([float(f.image.mean()) for f in sub], [grey(k) for k in (1, 3, 5)], atol=3)
    np.testing.assert_allclose(sub.timestamps, [0.1, 0.3, 0.5])


def test_video_needs_calibration(clip: tuple[Path, Path]) -> None:
    with pytest.raises(DatasetError, match="data.calib"):
        open_sequence(clip[0], DataConfig())


class FakeCapture:
    """Stands in for cv2.VideoCapture(index): yields 5 frames, then fails like an unplugged camera."""

    def __init__(self, index: int) -> None:
        self.index, self.k = index, 0

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return True

    def read(self) -> tuple[bool, np.ndarray | None]:
        if self.k >= 5:
            return False, None
        self.k += 1
        return True, np.full((H, W, 3), self.k * 10, np.uint8)

    def release(self) -> None:
        pass


def test_live_camera(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert camera_index("0") == 0 and camera_index("/dev/video2") == 2 and camera_index("clip.mp4") is None
    calib = tmp_path / "cam.txt"
    calib.write_text("60 60 31.5 23.5\n")
    monkeypatch.setattr(video_mod.cv2, "VideoCapture", FakeCapture)
    seq = open_sequence("0", DataConfig(calib=str(calib), stride=2))
    assert isinstance(seq, CameraSequence) and seq.live and seq.name == "camera0"
    with pytest.raises(TypeError, match="data.end"):
        len(seq)
    with pytest.raises(DatasetError, match="random access"):
        seq[0]
    frames = list(seq)  # until the camera stops delivering
    assert [int(f.image[0, 0, 0]) for f in frames] == [10, 30, 50]
    assert [f.index for f in frames] == [0, 1, 2] and len(seq.timestamps) == 3
    assert np.all(np.diff(seq.timestamps) >= 0) and frames[0].pose_wc is None
    bounded = open_sequence("/dev/video0", DataConfig(calib=str(calib), end=2))
    assert len(bounded) == 2 and len(list(bounded)) == 2
    with pytest.raises(DatasetError, match="data.calib"):
        open_sequence("1", DataConfig())
