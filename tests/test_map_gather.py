"""Batches gathered into one iSAM2 update (`backend.update_every`): the map's cost per keyframe falls, its
answer does not (every-Nth-keyframe retrieval, `loop.retrieval_every`, is tested in test_loop_closer.py).

Known answers: the synthetic hand-over (backend/simulate.py) has true poses; its frontend guesses are
perturbed, and the backend must bring their frame-to-frame motion at least halfway back to the truth
whether it inserts each batch alone or three at a time; with three at a time it makes a third of the
updates, and every batch still arrives (the trailing ones when the map is read at the end).
"""
from __future__ import annotations

import numpy as np
import pytest

from dinovo_slam.backend.simulate import simulate_handover, step_error
from dinovo_slam.config import load_config
from dinovo_slam.mapping import MapService
from dinovo_slam.types import FactorBatch

FRAMES = 40


@pytest.fixture(scope="module")
def handover():
    return simulate_handover(FRAMES, 30, 6, pixel_noise=0.3, depth_range=(3.0, 10.0), step=0.4,
                             guess_trans_sigma=0.05, seed=3)


def map_of(handover, every: int) -> MapService:
    cfg = load_config("default", [f"backend.update_every={every}", "backend.process=false"])
    service = MapService(cfg, handover.intrinsics)
    for k, batch in enumerate(handover.batches):
        service.add_batch(batch, k, 0)
    return service


@pytest.mark.parametrize("every", [1, 3])
def test_the_map_corrects_the_guesses_whether_batches_go_in_alone_or_gathered(handover, every: int) -> None:
    guess = step_error(handover.guesses_wc, handover.poses_wc)
    service = map_of(handover, every)
    poses = service.keyframe_poses()  # reads the map: the batches still gathered go in first
    assert set(poses) == set(handover.frame_ids)
    err = step_error(poses, handover.poses_wc)
    assert err <= 0.5 * guess, (err, guess)
    updates = [r for r in service.backend.records if r.kind == "batch"]
    n = len(handover.batches)
    # one update per batch (but batches whose patches wait for more edges), or one per three
    assert (len(updates) >= 0.9 * n) if every == 1 else (len(updates) <= -(-n // every)), (len(updates), n)


def test_gathered_batches_are_one_batch_with_the_latest_guesses() -> None:
    sim = simulate_handover(8, 5, 3, seed=1)
    a, b = sim.batches[2], sim.batches[3]
    both = FactorBatch.concat([a, b])
    assert both.num_edges == a.num_edges + b.num_edges
    np.testing.assert_array_equal(both.new_patch_ids, np.concatenate([a.new_patch_ids, b.new_patch_ids]))
    for f, T in both.pose_guesses_wc.items():
        np.testing.assert_array_equal(T, b.pose_guesses_wc.get(f, a.pose_guesses_wc.get(f)))
    assert FactorBatch.concat([a]) is a


@pytest.mark.parametrize("active", [0, 20])
def test_a_map_that_keeps_every_keyframe_warns_once_when_it_grows_long(handover, active: int, caplog,
                                                                       monkeypatch) -> None:
    """Without backend.active_keyframes the map's cost grows with every keyframe: past
    UNBOUNDED_WARN_KEYFRAMES (here 10 of the drive's 40) the run says so once and names the bounded
    preset; with active_keyframes it never does."""
    import logging

    import dinovo_slam.mapping as mapping

    monkeypatch.setattr(mapping, "UNBOUNDED_WARN_KEYFRAMES", 10)
    cfg = load_config("default", ["backend.process=false", f"backend.active_keyframes={active}"])
    service = MapService(cfg, handover.intrinsics)
    with caplog.at_level(logging.WARNING, logger="dinovo_slam.mapping"):
        for k, batch in enumerate(handover.batches):
            service.add_batch(batch, k, 0)
    warned = [r for r in caplog.records if "active_keyframes=0" in r.getMessage()]
    assert len(warned) == (1 if active == 0 else 0)
    if warned:
        assert "kitti_loop_long" in warned[0].getMessage()
