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
