"""The live view: the pipeline calls its viewer every frame without branching; off, it is a do-nothing
NullViewer; on without rerun installed, a clear error naming the extra, before any run folder exists."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from dinovo_slam import viewer as viewer_mod
from dinovo_slam.config import load_config
from dinovo_slam.pipeline import Pipeline
from dinovo_slam.viewer import NullViewer, RerunViewer, ViewerError, build_viewer, frame_patches, weight_colours

W, H, N = 160, 96, 14


@pytest.fixture(scope="module")
def tiny_kitti(tmp_path_factory) -> Path:
    """14 frames of blurred noise sliding 4 px per frame (enough texture and motion to initialise)."""
    import cv2

    seq = tmp_path_factory.mktemp("tiny") / "sequences" / "00"
    (seq / "image_0").mkdir(parents=True)
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur((rng.random((H + 40, W + 80)) * 255).astype(np.uint8), (5, 5), 1.5)
    for k in range(N):
        x = 10 + 4 * k
        assert cv2.imwrite(str(seq / "image_0" / f"{k:06d}.png"), tex[20:20 + H, x:x + W])
    (seq / "calib.txt").write_text("P0: 120 0 80 0 0 120 48 0 0 0 1 0\n")
    (seq / "times.txt").write_text("".join(f"{0.1 * k}\n" for k in range(N)))
    return seq


class RecordingViewer:
    def __init__(self) -> None:
        self.frames: list[int] = []
        self.patches: list[object] = []
        self.closed = 0

    def on_frame(self, frame, frontend, backend) -> None:
        self.frames.append(frame.index)
        self.patches.append(frame_patches(frontend, frame.index))

    def close(self) -> None:
        self.closed += 1


def test_viewer_off_is_the_null_viewer_and_does_nothing():
    v = build_viewer(False)
    assert isinstance(v, NullViewer)
    assert v.on_frame(object(), object(), None) is None and v.close() is None


def test_pipeline_calls_the_viewer_every_frame_and_closes_it(tiny_kitti, tmp_path, monkeypatch):
    rec = RecordingViewer()
    monkeypatch.setattr(viewer_mod, "build_viewer", lambda enabled, **kw: rec)
    cfg = load_config("default", ["output.save_plot=false"])
    result = Pipeline(cfg, tiny_kitti, tmp_path, show_progress=False).run()
    assert result.status == "ok"
    assert rec.frames == list(range(N)) and rec.closed == 1
    seen = [p for p in rec.patches if p is not None]
    assert seen, "no frame showed patches"
    for p in seen:  # pixels inside the image, weights in [0, 1]
        assert ((p.xy >= 0) & (p.xy < [W, H])).all()
        assert ((p.weight >= 0) & (p.weight <= 1)).all() and len(p.weight) == len(p.xy)


def test_weight_colours_run_from_red_to_green():
    c = weight_colours(np.array([0.0, 1.0, 2.0, -1.0]))
    assert c.dtype == np.uint8 and c.shape == (4, 3)
    assert c[0, 0] > 200 and c[0, 1] < 60  # weight 0: red
    assert c[1, 1] > 200 and c[1, 0] < 60  # weight 1: green
    np.testing.assert_array_equal(c[2], c[1])  # clipped
    np.testing.assert_array_equal(c[3], c[0])


def test_viewer_without_rerun_is_a_clear_error_before_any_run_folder(tiny_kitti, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun -> ImportError, installed or not
    with pytest.raises(ViewerError, match=r"pip install 'dinovo-slam\[viewer\]'"):
        RerunViewer()
    cfg = load_config("default", ["output.viewer=true"])
    with pytest.raises(ViewerError, match="rerun"):
        Pipeline(cfg, tiny_kitti, tmp_path / "out", show_progress=False).run()
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_rerun_viewer_logs_into_a_memory_recording(tiny_kitti, tmp_path, monkeypatch):
    rr = pytest.importorskip("rerun")
    rec = rr.RecordingStream("dinovo-test")
    mem = rec.memory_recording()
    viewer = RerunViewer(recording=rec)
    monkeypatch.setattr(viewer_mod, "build_viewer", lambda enabled, **kw: viewer)
    monkeypatch.setattr(viewer_mod, "MAP_EVERY", 5)
    cfg = load_config("default", ["output.save_plot=false"])
    result = Pipeline(cfg, tiny_kitti, tmp_path, show_progress=False).run()
    assert result.status == "ok" and viewer.frames == N
    assert len(mem.drain_as_bytes()) > 10_000  # images, patches, trajectory were logged


def test_run_viewer_flag_without_rerun_exits_2_naming_the_extra(tiny_kitti, tmp_path):
    import subprocess

    script = ("import sys; sys.modules['rerun'] = None; from dinovo_slam.cli import main; "
              "sys.argv = ['dinovo', *sys.argv[1:]]; main()")
    proc = subprocess.run([sys.executable, "-c", script, "run", str(tiny_kitti), "--viewer", "--out",
                           str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "dinovo-slam[viewer]" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


def test_viewer_save_writes_a_recording_file(tiny_kitti, tmp_path):
    pytest.importorskip("rerun")
    rrd = tmp_path / "view.rrd"
    cfg = load_config("default", ["output.save_plot=false", "output.viewer=true", f"output.viewer_save={rrd}"])
    result = Pipeline(cfg, tiny_kitti, tmp_path / "out", show_progress=False).run()
    assert result.status == "ok"
    assert rrd.stat().st_size > 10_000
