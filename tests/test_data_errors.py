"""Errors name the file and the problem: missing image, calibration, bad timestamps, short poses, unknown path."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dinovo_slam.config import DataConfig
from dinovo_slam.data import load_calib, open_sequence
from dinovo_slam.errors import DatasetError


def img(i: int = 0, w: int = 32, h: int = 24) -> np.ndarray:
    return np.full((h, w), 20 * i, np.uint8)


def tum(root: Path, n: int = 4, extra: str = "") -> Path:
    (root / "rgb").mkdir(parents=True)
    lines = ["# timestamp filename"]
    for i in range(n):
        cv2.imwrite(str(root / "rgb" / f"{i}.png"), img(i))
        lines.append(f"{100 + 0.1 * i:.3f} rgb/{i}.png")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n" + extra)
    return root


def kitti(root: Path, n: int = 4, poses: int = 4, calib: str = "P0: 50 0 16 0 0 50 12 0 0 0 1 0\n") -> Path:
    seq = root / "sequences" / "00"
    (seq / "image_0").mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(seq / "image_0" / f"{i:06d}.png"), img(i))
    (seq / "calib.txt").write_text(calib)
    (seq / "times.txt").write_text("".join(f"{0.1 * i}\n" for i in range(n)))
    (root / "poses").mkdir()
    (root / "poses" / "00.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * poses)
    return seq


def test_missing_image_mid_sequence(tmp_path: Path) -> None:
    root = tum(tmp_path / "t")
    (root / "rgb" / "2.png").unlink()
    seq = open_sequence(root, DataConfig())  # listing succeeds; the frame fails when read
    assert len(seq) == 4
    it = iter(seq)
    next(it), next(it)
    with pytest.raises(DatasetError, match=r"image not found: .*rgb/2\.png"):
        next(it)
    with pytest.raises(DatasetError, match=r"rgb/2\.png"):
        seq[2]
    assert seq[3].image.shape == (24, 32, 3)


def test_missing_kitti_image_and_corrupt_image(tmp_path: Path) -> None:
    seq_dir = kitti(tmp_path)
    (seq_dir / "image_0" / "000001.png").unlink()
    (seq_dir / "image_0" / "000003.png").write_bytes(b"not a png")
    seq = open_sequence(tmp_path, DataConfig())
    with pytest.raises(DatasetError, match=r"image_0/000001\.png"):
        seq[1]
    with pytest.raises(DatasetError, match=r"cannot decode image .*000003\.png"):
        seq[3]


def test_image_size_change_mid_sequence(tmp_path: Path) -> None:
    root = tum(tmp_path / "t")
    cv2.imwrite(str(root / "rgb" / "2.png"), img(2, w=40))
    seq = open_sequence(root, DataConfig())
    with pytest.raises(DatasetError, match=r"2\.png: image is 40x24, expected 32x24"):
        list(seq)


def test_missing_calibration(tmp_path: Path) -> None:
    folder = tmp_path / "imgs"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), img())
    with pytest.raises(DatasetError, match=r"calibration not found: .*calib\.txt"):
        open_sequence(folder, DataConfig(reader="folder"))
    with pytest.raises(DatasetError, match="calibration file not found: .*nope.txt"):
        open_sequence(folder, DataConfig(reader="folder", calib=str(tmp_path / "nope.txt")))
    kitti(tmp_path / "k", calib="P1: 50 0 16 0 0 50 12 0 0 0 1 0\n")
    with pytest.raises(DatasetError, match=r"calib\.txt: no 'P0:' line"):
        open_sequence(tmp_path / "k", DataConfig())
    bad = tmp_path / "bad.txt"
    bad.write_text("500 500 320\n")
    with pytest.raises(DatasetError, match=r"bad\.txt: calibration must be"):
        load_calib(bad)


def test_bad_timestamp_line(tmp_path: Path) -> None:
    root = tum(tmp_path / "t", extra="10x.5 rgb/0.png\n")
    with pytest.raises(DatasetError, match=r"rgb\.txt:6: cannot parse timestamp '10x\.5'"):
        open_sequence(root, DataConfig())
    seq_dir = kitti(tmp_path / "k")
    (seq_dir / "times.txt").write_text("0.0\n0.1\nabc\n0.3\n")
    with pytest.raises(DatasetError, match=r"times\.txt:3: cannot parse timestamp 'abc'"):
        open_sequence(tmp_path / "k", DataConfig())
    folder = tmp_path / "f"
    folder.mkdir()
    for i in range(2):
        cv2.imwrite(str(folder / f"{i}.png"), img(i))
    (folder / "calib.txt").write_text("50 50 16 12\n")
    (folder / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0 1\n2.O 0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"groundtruth\.txt:2: cannot parse value '2\.O'"):
        open_sequence(folder, DataConfig())


def test_short_kitti_poses(tmp_path: Path) -> None:
    kitti(tmp_path, n=5, poses=3)
    with pytest.raises(DatasetError, match=r"poses/00\.txt has 3 poses but the sequence has 5 frames"):
        open_sequence(tmp_path, DataConfig())


def test_unknown_and_missing_paths(tmp_path: Path) -> None:
    with pytest.raises(DatasetError) as err:
        open_sequence(tmp_path / "nothing_here", DataConfig())
    msg = str(err.value)
    assert "nothing_here" in msg and "does not exist" in msg
    for looked_for in ("KITTI", "rgb.txt", "mav0", "image_left", ".bag", "metadata.yaml", "video", "calib.txt"):
        assert looked_for in msg
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="empty: it matches no known dataset layout"):
        open_sequence(tmp_path / "empty", DataConfig())
    with pytest.raises(DatasetError, match="TUM sequence folder not found"):
        open_sequence(tmp_path / "nothing_here", DataConfig(reader="tum"))
    with pytest.raises(DatasetError, match="EuRoC folder not found"):
        open_sequence(tmp_path / "empty", DataConfig(reader="euroc"))


def test_several_kitti_sequences_and_empty_selection(tmp_path: Path) -> None:
    kitti(tmp_path)
    other = tmp_path / "sequences" / "01"
    (other / "image_0").mkdir(parents=True)
    (other / "calib.txt").write_text("P0: 50 0 16 0 0 50 12 0 0 0 1 0\n")
    with pytest.raises(DatasetError, match=r"several KITTI sequences \(00, 01\)"):
        open_sequence(tmp_path, DataConfig())
    with pytest.raises(DatasetError, match="select no frame of the 4 available"):
        open_sequence(tmp_path / "sequences" / "00", DataConfig(start=10))
