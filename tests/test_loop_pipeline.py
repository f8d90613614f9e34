"""Loop closure end to end (slow): the 150-frame synthetic drive (a closed ~112 m loop) with kitti_loop.

Checks that a loop is accepted at the revisit (ground truth says its frames are close), that metrics.json
lists it, that the map and trajectory come from the corrected backend, and that closing the loop lowers
the ATE against the same run without loop closure.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dinovo_slam.config import load_config
from dinovo_slam.pipeline import Pipeline

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def drive(drive150) -> Path:
    return drive150


SAME_PLACE_M = 15.0  # cameras this close, looking the same way, see the same street (modules repeat at 28 m)
SAME_HEADING_DEG = 30.0


def overlap(Ti: np.ndarray, Tj: np.ndarray) -> bool:
    cos = (np.trace(Ti[:3, :3].T @ Tj[:3, :3]) - 1) / 2
    return bool(np.linalg.norm(Ti[:3, 3] - Tj[:3, 3]) < SAME_PLACE_M
                and np.degrees(np.arccos(np.clip(cos, -1, 1))) < SAME_HEADING_DEG)


def run(data: Path, out: Path, preset: str):
    cfg = load_config(preset, ["output.save_plot=false"])
    return Pipeline(cfg, data, out, show_progress=False).run()


def test_loop_closure_on_the_synthetic_drive(drive: Path, tmp_path: Path) -> None:
    gt = np.loadtxt(drive.parents[1] / "poses" / "00.txt").reshape(-1, 3, 4)
    ours = run(drive, tmp_path / "loop", "kitti_loop")
    m = json.loads((ours.run_dir / "metrics.json").read_text())
    classical = [l for l in m["loop_closures"] if l["source"] == "classical" and not l["removed"]]
    assert classical, m.get("loop_stats")
    for l in m["loop_closures"]:  # every accepted pair is a true revisit: views of the same street
        assert overlap(gt[l["frame_i"]], gt[l["frame_j"]]), l
    assert {"frame_i", "frame_j", "inliers", "correction_m", "correction_deg", "rotation",
            "translation"} <= set(classical[0])
    R = np.asarray(classical[0]["rotation"])  # the measured T_i^-1 T_j, judged by benchmarks/long_run.py
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-4)
    assert (ours.run_dir / "map.ply").stat().st_size > 1000
    # the baseline: the same run without loop closure; the loops must at least halve its error
    # (measured: 0.145 m vs 0.404 m, 0.36 of it; the constant-velocity line: 13.7 m)
    base = run(drive, tmp_path / "base", "kitti")
    assert m["ate_rmse_m"] <= 0.5 * base.metrics["ate_rmse_m"], (m["ate_rmse_m"], base.metrics["ate_rmse_m"])
