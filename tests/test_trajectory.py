"""Trajectory files: TUM / KITTI round trips, auto-detection, every error names the file and the line."""
from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dinovo_slam.errors import TrajectoryError
from dinovo_slam.trajectory import (
    Trajectory,
    read_times,
    read_trajectory,
    write_kitti,
    write_times,
    write_tum,
)


def random_trajectory(n: int = 40, seed: int = 0, t0: float = 1305031102.175304) -> Trajectory:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=1.5, size=(n, 3))).as_matrix()
    poses[:, :3, 3] = np.cumsum(rng.normal(scale=3.0, size=(n, 3)), axis=0) + [512.25, -33.0, 1e3]
    stamps = t0 + np.cumsum(rng.uniform(0.01, 0.1, size=n))
    return Trajectory(stamps, poses)


def raises_at(path, line: int | None, *match: str):
    """Context manager: a TrajectoryError whose message names `path` (and `path:line`)."""
    pattern = re.escape(f"{path}:{line}:") if line is not None else re.escape(str(path))
    for m in match:
        pattern += ".*" + m
    return pytest.raises(TrajectoryError, match=pattern)


# --- round trips ---------------------------------------------------------------------------------


def test_tum_round_trip_exact(tmp_path):
    traj = random_trajectory()
    path = write_tum(tmp_path / "t.txt", traj)
    back = read_trajectory(path)
    assert back.has_timestamps
    np.testing.assert_allclose(back.timestamps, traj.timestamps, rtol=0, atol=1e-9)
    np.testing.assert_allclose(back.poses, traj.poses, rtol=0, atol=1e-9)
    # timestamps and positions are written exactly (shortest repr round trip)
    assert np.array_equal(back.timestamps, traj.timestamps)
    assert np.array_equal(back.positions, traj.positions)


def test_kitti_round_trip_exact(tmp_path):
    traj = random_trajectory(seed=1)
    path = write_kitti(tmp_path / "k.txt", traj)
    back = read_trajectory(path)
    assert not back.has_timestamps
    np.testing.assert_array_equal(back.timestamps, np.arange(len(traj)))
    np.testing.assert_allclose(back.poses, traj.poses, rtol=0, atol=1e-9)
    assert len(path.read_text().splitlines()[0].split()) == 12


def test_kitti_with_times_file(tmp_path):
    traj = random_trajectory(seed=2)
    path = write_kitti(tmp_path / "k.txt", traj)
    times = write_times(tmp_path / "times.txt", traj)
    back = read_trajectory(path, times=times)
    assert back.has_timestamps
    np.testing.assert_array_equal(back.timestamps, traj.timestamps)
    np.testing.assert_array_equal(read_times(times), traj.timestamps)


def test_output_precision_at_least_nine_significant_digits(tmp_path):
    traj = random_trajectory(n=3)
    traj.poses[0, :3, 3] = [1.0 / 3.0, 123456.789012345, -2.0 / 7.0]
    write_tum(tmp_path / "t.txt", traj)
    write_kitti(tmp_path / "k.txt", traj)
    tum = read_trajectory(tmp_path / "t.txt")
    kitti = read_trajectory(tmp_path / "k.txt")
    for back in (tum, kitti):
        np.testing.assert_allclose(back.positions[0], traj.positions[0], rtol=1e-15, atol=0)


def test_tum_quaternions_normalised_and_comments(tmp_path):
    # a 90 degree rotation about z written with a quaternion of norm 2, comments and blank lines around it
    path = tmp_path / "q.txt"
    path.write_text("# header\n\n0.0 1 2 3 0 0 1.41421356237 1.41421356237  # trailing\n1.5 0 0 0 0 0 0 3\n")
    traj = read_trajectory(path)
    np.testing.assert_allclose(traj.rotations[0], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-10)
    np.testing.assert_allclose(traj.rotations[1], np.eye(3), atol=1e-15)
    np.testing.assert_array_equal(traj.positions[0], [1, 2, 3])
    np.testing.assert_array_equal(traj.timestamps, [0.0, 1.5])


def test_tum_quaternion_convention_matches_evo(tmp_path):
    from evo.tools import file_interface

    traj = random_trajectory(seed=3)
    path = write_tum(tmp_path / "t.txt", traj)
    ev = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(np.stack(ev.poses_se3), traj.poses, atol=1e-9)


def test_evo_conversion_round_trip():
    traj = random_trajectory(seed=4)
    ev = traj.to_evo()
    assert ev.num_poses == len(traj)
    back = Trajectory.from_evo(ev)
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-12)
    np.testing.assert_array_equal(back.timestamps, traj.timestamps)
    assert ev.check()[0]


def test_kitti_rotation_within_tolerance_is_projected(tmp_path):
    traj = random_trajectory(n=5, seed=5)
    rows = traj.poses[:, :3, :].reshape(len(traj), 12)
    path = tmp_path / "k.txt"
    np.savetxt(path, rows, fmt="%.6e")  # KITTI ground truth precision
    back = read_trajectory(path)
    r = back.rotations
    np.testing.assert_allclose(np.einsum("nji,njk->nik", r, r), np.tile(np.eye(3), (5, 1, 1)), atol=1e-12)
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-5)


# --- errors name the file and the line -----------------------------------------------------------

GOOD_TUM = "0.0 0 0 0 0 0 0 1\n"


@pytest.mark.parametrize(
    "text, line, what",
    [
        (GOOD_TUM + "# c\n0.1 0 0 0 0 0 1\n", 3, "expected 8 values.*found 7"),
        (GOOD_TUM + "0.1 0 0 0 0 0 0 1 9\n", 2, "expected 8 values.*found 9"),
        (GOOD_TUM + "0.1 0 abc 0 0 0 0 1\n", 2, "not a number.*abc"),
        (GOOD_TUM + "0.1 0 0 nan 0 0 0 1\n", 2, "not finite"),
        (GOOD_TUM + "0.1 0 0 inf 0 0 0 1\n", 2, "not finite"),
        (GOOD_TUM + "0.2 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n", 3, "strictly increasing"),
        (GOOD_TUM + "0.0 0 0 0 0 0 0 1\n", 2, "strictly increasing"),
        (GOOD_TUM + "0.1 0 0 0 0 0 0 0\n", 2, "quaternion"),
        ("\n# only\n0 1 2 3 4\n", 3, "cannot detect the format from 5 values"),
    ],
)
def test_tum_errors(tmp_path, text, line, what):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with raises_at(path, line, what):
        read_trajectory(path)


def kitti_line(rot: np.ndarray, t=(0.0, 0.0, 0.0)) -> str:
    m = np.hstack([rot, np.reshape(t, (3, 1))])
    return " ".join(f"{v:.9e}" for v in m.reshape(-1)) + "\n"


GOOD_KITTI = kitti_line(np.eye(3))


@pytest.mark.parametrize(
    "text, line, what",
    [
        (GOOD_KITTI + GOOD_KITTI + " ".join(["0"] * 11) + "\n", 3, "expected 12 values.*found 11"),
        (GOOD_KITTI + GOOD_KITTI.replace("0.000000000e+00", "zero", 1), 2, "not a number.*zero"),
        (GOOD_KITTI + GOOD_KITTI.replace("0.000000000e+00", "-inf", 1), 2, "not finite"),
        (GOOD_KITTI + kitti_line(np.diag([1.0, 1.0, 1.01])), 2, "not orthonormal"),
        (GOOD_KITTI + kitti_line(np.diag([1.0, 1.0, -1.0])), 2, "not orthonormal.*det"),
        (GOOD_KITTI + kitti_line(2.0 * np.eye(3)), 2, "not orthonormal"),
    ],
)
def test_kitti_errors(tmp_path, text, line, what):
    path = tmp_path / "bad_kitti.txt"
    path.write_text(text)
    with raises_at(path, line, what):
        read_trajectory(path)


def test_explicit_format_mismatch_names_line(tmp_path):
    path = tmp_path / "tum.txt"
    path.write_text(GOOD_TUM)
    with raises_at(path, 1, "expected 12 values"):
        read_trajectory(path, fmt="kitti")


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n   \n"])
def test_empty_file(tmp_path, text):
    path = tmp_path / "empty.txt"
    path.write_text(text)
    with raises_at(path, None, "empty"):
        read_trajectory(path)


def test_missing_file(tmp_path):
    with raises_at(tmp_path / "nope.txt", None, "not found"):
        read_trajectory(tmp_path / "nope.txt")


def test_times_file_errors(tmp_path):
    kitti = tmp_path / "k.txt"
    kitti.write_text(GOOD_KITTI * 3)
    times = tmp_path / "times.txt"
    times.write_text("0.0\n0.1\n")
    with raises_at(times, None, "2 timestamps for the 3 poses"):
        read_trajectory(kitti, times=times)
    times.write_text("0.0\n0.2\n0.1\n")
    with raises_at(times, 3, "strictly increasing"):
        read_trajectory(kitti, times=times)
    times.write_text("0.0\n0.1 7\n0.2\n")
    with raises_at(times, 2, "expected 1 values"):
        read_trajectory(kitti, times=times)
    times.write_text("0.0\nx\n0.2\n")
    with raises_at(times, 2, "not a number"):
        read_trajectory(kitti, times=times)
    tum = tmp_path / "t.txt"
    tum.write_text(GOOD_TUM)
    with raises_at(tum, None, "own timestamps"):
        read_trajectory(tum, times=times)


def test_constructor_checks_shapes():
    with pytest.raises(TrajectoryError, match="shape"):
        Trajectory(np.zeros(3), np.zeros((3, 3, 4)))
    with pytest.raises(TrajectoryError, match="2 timestamps for 3 poses"):
        Trajectory(np.zeros(2), np.tile(np.eye(4), (3, 1, 1)))
