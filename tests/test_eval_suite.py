"""`dinovo eval-suite`: finding the standard sequences by each dataset's layout, the paper-layout table
(Markdown/CSV) whose numbers are the runs' own, failures recorded as x, parallel runs giving the same table."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dinovo_slam.eval_suite import FAILED, SEQUENCES, SuiteError, find_sequences, run_suite

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"
KITTI = SHARED / "kitti_odometry_subset"
EUROC = SHARED / "euroc_V1_01_easy_head"
DINOVO = Path(sys.executable).parent / "dinovo"


def touch(path: Path, text: str = "") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_kitti_sequences_are_found_by_layout(tmp_path):
    for s in ("00", "06", "10", "11"):  # 11 has no public ground truth: not a standard sequence
        touch(tmp_path / "dataset" / "sequences" / s / "calib.txt")
    (tmp_path / "dataset" / "sequences" / "07").mkdir()  # no calib.txt: not a sequence
    found = find_sequences("kitti", tmp_path)
    assert list(found) == ["00", "06", "10"]
    assert found["06"] == tmp_path / "dataset" / "sequences" / "06"


def test_tum_euroc_tartanair_names_are_mapped(tmp_path):
    for name in ("rgbd_dataset_freiburg1_desk2", "rgbd_dataset_freiburg1_desk", "fr1_xyz_head",
                 "rgbd_dataset_freiburg2_desk", "room"):
        touch(tmp_path / "tum" / name / "rgb.txt")
    tum = find_sequences("tum", tmp_path / "tum")
    assert list(tum) == ["desk", "desk2", "room", "xyz"]  # standard order; fr2 is not in the fr1 list
    assert tum["desk2"].name == "rgbd_dataset_freiburg1_desk2" and tum["xyz"].name == "fr1_xyz_head"
    for name in ("MH_01_easy", "euroc_V1_01_easy_head", "V2_03_difficult", "MH_06_x", "V1_011"):
        (tmp_path / "euroc" / "x" / name / "mav0").mkdir(parents=True)
    assert list(find_sequences("euroc", tmp_path / "euroc")) == ["MH_01", "V1_01", "V2_03"]
    for name in ("ME003", "MH007_clip", "ME008"):
        (tmp_path / "ta" / name / "image_left").mkdir(parents=True)
        touch(tmp_path / "ta" / name / "pose_left.txt")
    assert list(find_sequences("tartanair", tmp_path / "ta")) == ["ME003", "MH007"]
    assert len(SEQUENCES["tartanair"]) == 16 and len(SEQUENCES["kitti"]) == 11


@pytest.mark.skipif(not EUROC.is_dir(), reason="../shared/datasets/euroc_V1_01_easy_head absent")
def test_a_root_that_is_one_clip_is_its_sequence():
    assert find_sequences("euroc", EUROC) == {"V1_01": EUROC}


def test_unknown_dataset_and_empty_root_are_clear_errors(tmp_path):
    with pytest.raises(SuiteError, match="unknown dataset 'nyu'"):
        run_suite("nyu", tmp_path)
    with pytest.raises(SuiteError, match="no kitti sequence under"):
        run_suite("kitti", tmp_path)


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory) -> Path:
    """The KITTI subset's sequence 06, next to a sequence 00 whose calibration is broken (that run fails)."""
    if not KITTI.is_dir():
        pytest.skip("../shared/datasets/kitti_odometry_subset absent")
    root = tmp_path_factory.mktemp("kitti_root")
    (root / "sequences").mkdir()
    (root / "poses").mkdir()
    os.symlink(KITTI / "sequences" / "06", root / "sequences" / "06")
    os.symlink(KITTI / "poses" / "06.txt", root / "poses" / "06.txt")
    broken = root / "sequences" / "00"
    (broken / "image_0").mkdir(parents=True)
    os.symlink(KITTI / "sequences" / "06" / "image_0" / "000000.png", broken / "image_0" / "000000.png")
    touch(broken / "calib.txt", "P0: not numbers\n")
    touch(broken / "times.txt", "0.0\n")
    return root


OVERRIDES = ["data.end=14", "output.save_map=false", "output.save_plot=false"]


@pytest.fixture(scope="module")
def sequential(kitti_root, tmp_path_factory):
    return run_suite("kitti", kitti_root, trials=1, jobs=1, overrides=OVERRIDES,
                     out=tmp_path_factory.mktemp("suite"), show_progress=False)


def test_suite_table_holds_the_runs_ate_and_failures_as_x(sequential):
    res = sequential
    assert list(res.sequences) == ["00", "06"]
    by_seq = {t.sequence: t for t in res.trials}
    assert by_seq["00"].status == "failed" and "calib" in by_seq["00"].error.lower()
    good = by_seq["06"]
    assert good.ok
    metrics = json.loads((Path(good.run_dir) / "metrics.json").read_text())
    assert metrics["frames"] == 14 and metrics["ate_rmse_m"] == pytest.approx(good.ate_rmse_m)
    # CSV: the paper's layout, sequences as columns, Avg last; failed sequence x, Avg over the others
    rows = list(csv.reader((res.out_dir / "table.csv").read_text().splitlines()))
    assert rows[0] == ["Method", "00", "06", "Avg"]
    assert rows[1][1] == FAILED
    assert float(rows[1][2]) == pytest.approx(good.ate_rmse_m, abs=5e-4)
    assert float(rows[1][3]) == pytest.approx(good.ate_rmse_m, abs=5e-4)
    md = (res.out_dir / "table.md").read_text()
    assert "| Method | 00 | 06 | Avg |" in md and f"| {FAILED} |" in md
    assert "Not found under the root (not run): 01, 02, 03, 04, 05, 07, 08, 09, 10." in md
    assert (res.out_dir / "ate.png").stat().st_size > 1000
    saved = json.loads((res.out_dir / "results.json").read_text())
    assert saved["per_sequence"]["00"]["mean"] is None and saved["average"] == pytest.approx(good.ate_rmse_m)


def test_parallel_trials_give_the_same_table(kitti_root, sequential, tmp_path):
    """Two seeds in two spawned processes: per-trial rows and the mean; the classical frontend is
    deterministic, so both seeds and the sequential run agree."""
    seq = sequential
    par = run_suite("kitti", kitti_root, trials=2, jobs=2, overrides=OVERRIDES, out=tmp_path / "b",
                    show_progress=False)
    assert sorted((t.sequence, t.trial) for t in par.trials) == [("00", 0), ("00", 1), ("06", 0), ("06", 1)]
    ate = {t.trial: t.ate_rmse_m for t in par.trials if t.sequence == "06"}
    ref = next(t.ate_rmse_m for t in seq.trials if t.sequence == "06")
    assert ate[0] == pytest.approx(ref, rel=1e-9) and ate[1] == pytest.approx(ref, rel=1e-6)
    rows = list(csv.reader((par.out_dir / "table.csv").read_text().splitlines()))
    assert [r[0] for r in rows[1:]] == [rows[1][0], "seed 0", "seed 1"]
    assert all(r[1] == FAILED for r in rows[1:])


def test_cli_unknown_dataset_exits_2(tmp_path):
    exe = [str(DINOVO)] if DINOVO.exists() else [sys.executable, "-m", "dinovo_slam.cli"]
    proc = subprocess.run([*exe, "eval-suite", "nyu", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "unknown dataset 'nyu'" in proc.stderr
