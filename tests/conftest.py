"""Suite-wide test settings."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

# Tests check behaviour, not speed; on a small shared machine torch's default thread pool makes the many
# small operations of these tests several times slower than one thread (measured: 5-10x under load).
torch.set_num_threads(1)


DRIVE_FRAMES = 150


@pytest.fixture(scope="session")
def drive150(tmp_path_factory) -> Path:
    """The 150-frame synthetic drive (driving_loop, seed 0, 640x192, ~112 m), rendered once per test session
    and shared by every test file that runs SLAM on it. Tests read it; none may write into it."""
    from dinovo_slam.synth import render_world

    return render_world("driving_loop", tmp_path_factory.getbasetemp() / f"drive{DRIVE_FRAMES}-s0",
                        frames=DRIVE_FRAMES, seed=0)


@pytest.fixture(scope="session")
def default_run150(drive150: Path, tmp_path_factory):
    """The default preset on drive150 (classical frontend, iSAM2 in the map worker, one thread, no plot): one
    run shared by the tests that check its accuracy (test_pipeline) and its worker (test_map_process).
    Tests read its run folder; none may write into it."""
    from dinovo_slam.config import load_config
    from dinovo_slam.pipeline import Pipeline

    cfg = load_config("default", ["output.save_plot=false", "runtime.threads=1", "backend.process=true"])
    return Pipeline(cfg, drive150, tmp_path_factory.mktemp("default_run150"), show_progress=False).run()


CITY_TURN_FRAMES, CITY_TURN_SEED = 160, 5
CITY_TURN_SIZE = (640, 192)


@pytest.fixture(scope="session")
def city_turn160(tmp_path_factory) -> Path:
    """A 160-frame city drive (seed 5, 640x192, ~134 m) with one left turn of 90 degrees at frames 33-72
    (world.json layout.turns), rendered once per test session (~9 s). Tests read it; none may write into it."""
    from dinovo_slam.synth import render_world

    w, h = CITY_TURN_SIZE
    return render_world("city", tmp_path_factory.getbasetemp() / f"city{CITY_TURN_FRAMES}-s{CITY_TURN_SEED}",
                        frames=CITY_TURN_FRAMES, seed=CITY_TURN_SEED, width=w, height=h)


CITY_ONSET_ROUTE, CITY_ONSET_SEED, CITY_ONSET_CLIP = 500, 202, (125, 60)


@pytest.fixture(scope="session")
def city_turn_onset(tmp_path_factory) -> Path:
    """60 frames at KITTI's resolution (1241x376) of city seed 202's 500-frame route, frames 125-184: a
    straight stretch, then a turn of ~3 degrees per frame from frame ~20 on (84 degrees by the end; ~52 m). Rendered once per
    test session (~15 s). Tests read it; none may write into it."""
    from dinovo_slam.synth import render_world

    return render_world("city", tmp_path_factory.getbasetemp() / "city-onset-s202", frames=CITY_ONSET_ROUTE,
                        seed=CITY_ONSET_SEED, clip=CITY_ONSET_CLIP)
