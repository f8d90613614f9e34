"""Run folders: OUT/<YYYYmmdd-HHMMSS>, never overwritten, OUT/latest; atomic JSON with numpy values."""
from __future__ import annotations

import json
import logging
import re
import time
from pathlib import Path

import numpy as np
import pytest

from dinovo_slam import run_folder
from dinovo_slam.run_folder import attach_log_file, create_run_folder, write_json

STAMP = re.compile(r"^\d{8}-\d{6}$")


def test_create_run_folder_makes_a_timestamped_folder(tmp_path: Path) -> None:
    out = tmp_path / "out" / "deeper"  # parents are created
    before = time.strftime("%Y%m%d-%H%M%S")
    run = create_run_folder(out)
    after = time.strftime("%Y%m%d-%H%M%S")
    assert run.is_dir() and run.parent == out
    assert STAMP.match(run.name), run.name
    assert before <= run.name <= after
    assert list(run.iterdir()) == []
    latest = out / "latest"
    assert latest.is_symlink() and latest.resolve() == run.resolve()
    assert str(latest.readlink()) == run.name  # relative: the OUT folder may be moved


def test_same_second_gives_a_new_folder_and_never_overwrites(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(run_folder.time, "strftime", lambda fmt: "20240102-030405")
    first = create_run_folder(tmp_path)
    (first / "metrics.json").write_text("{\"frames\": 1}\n")
    second = create_run_folder(tmp_path)
    third = create_run_folder(tmp_path)
    assert [first.name, second.name, third.name] == ["20240102-030405", "20240102-030405-1", "20240102-030405-2"]
    assert (first / "metrics.json").read_text() == "{\"frames\": 1}\n"  # untouched
    assert list(second.iterdir()) == [] and list(third.iterdir()) == []
    assert (tmp_path / "latest").resolve() == third.resolve()


def test_back_to_back_calls_make_different_folders(tmp_path: Path) -> None:
    runs = [create_run_folder(tmp_path) for _ in range(3)]
    assert len({r.name for r in runs}) == 3
    assert all(r.is_dir() for r in runs)
    assert (tmp_path / "latest").resolve() == runs[-1].resolve()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([r.name for r in runs] + ["latest"])  # no temp links


def test_latest_moves_to_the_newest(tmp_path: Path, monkeypatch) -> None:
    stamps = iter(["20240101-000000", "20240101-000001"])
    monkeypatch.setattr(run_folder.time, "strftime", lambda fmt: next(stamps))
    a = create_run_folder(tmp_path)
    assert (tmp_path / "latest").resolve() == a.resolve()
    b = create_run_folder(tmp_path)
    assert (tmp_path / "latest").resolve() == b.resolve()
    assert a.is_dir()


def test_write_json_handles_numpy_and_paths(tmp_path: Path) -> None:
    path = tmp_path / "metrics.json"
    data = {
        "frames": np.int64(10), "fps": np.float32(2.5), "wall_s": np.float64(4.0), "ok": np.bool_(True),
        "xyz": np.arange(3, dtype=np.int32), "m": np.eye(2), "where": tmp_path / "a.txt", "plain": [1, "x", None],
    }
    write_json(path, data)
    back = json.loads(path.read_text())
    assert back == {"frames": 10, "fps": 2.5, "wall_s": 4.0, "ok": True, "xyz": [0, 1, 2],
                    "m": [[1.0, 0.0], [0.0, 1.0]], "where": str(tmp_path / "a.txt"), "plain": [1, "x", None]}
    assert type(back["frames"]) is int and type(back["ok"]) is bool
    assert path.read_text().endswith("\n")
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]  # no .tmp left behind


def test_write_json_replaces_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "metrics.json"
    write_json(path, {"frames": 1})
    write_json(path, {"frames": 2})
    assert json.loads(path.read_text()) == {"frames": 2}
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_write_json_failure_keeps_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "metrics.json"
    write_json(path, {"frames": 1})
    with pytest.raises(TypeError, match="not JSON serialisable"):
        write_json(path, {"frames": object()})
    assert json.loads(path.read_text()) == {"frames": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_write_json_goes_through_a_rename(tmp_path: Path, monkeypatch) -> None:
    """The final name only ever appears complete: the data is written elsewhere, then os.replace'd."""
    seen = []
    real_replace = run_folder.os.replace

    def spy(src, dst):
        seen.append((Path(src).name, Path(dst).name, json.loads(Path(src).read_text())))
        assert not Path(dst).exists()
        return real_replace(src, dst)

    monkeypatch.setattr(run_folder.os, "replace", spy)
    write_json(tmp_path / "metrics.json", {"a": 1})
    assert seen == [("metrics.json.tmp", "metrics.json", {"a": 1})]


def test_attach_log_file_writes_log_txt(tmp_path: Path) -> None:
    handler = attach_log_file(tmp_path)
    try:
        logging.getLogger("dinovo_slam.test_run_folder").info("hello run folder")
    finally:
        logging.getLogger("dinovo_slam").removeHandler(handler)
        handler.close()
    text = (tmp_path / "log.txt").read_text()
    assert "hello run folder" in text and "INFO" in text
