"""`backend.max_landmarks_per_frame`: each keyframe hosts at most N landmarks in iSAM2, its best-observed
patches, and the map still corrects the frontend's guesses.

Known answers: the synthetic hand-over (backend/simulate.py) has true poses and knows every patch's
observations; the guesses are perturbed, and the capped map must still bring their frame-to-frame motion at
least halfway back to the truth (the trivial baseline: the guesses themselves).
"""
from __future__ import annotations

import numpy as np
import pytest

from dinovo_slam.backend.simulate import simulate_handover, step_error
from dinovo_slam.config import load_config
from dinovo_slam.mapping import MapService

FRAMES, PATCHES, CAP = 30, 30, 10


@pytest.fixture(scope="module")
def handover():
    # a short lifetime and patches all over the image: some leave the view after one or two frames, so the
    # patches of a host differ in how many frames observe them
    return simulate_handover(FRAMES, PATCHES, 6, pixel_noise=0.3, depth_range=(3.0, 10.0), step=0.6,
                             guess_trans_sigma=0.05, seed=5)


def map_of(handover, cap: int | None) -> MapService:
    sets = ["backend.process=false"] + ([f"backend.max_landmarks_per_frame={cap}"] if cap else [])
    service = MapService(load_config("default", sets), handover.intrinsics)
    for k, batch in enumerate(handover.batches):
        service.add_batch(batch, k, 0)
    service.keyframe_poses()  # everything in
    return service


def targets_per_patch(handover) -> dict[int, int]:
    """Distinct target frames of each patch, from the batches (every edge has weight 1 here)."""
    seen: dict[int, set[int]] = {}
    for b in handover.batches:
        for p, t in zip(b.patch_ids.tolist(), b.target_frame.tolist()):
            seen.setdefault(p, set()).add(t)
    return {p: len(s) for p, s in seen.items()}


def test_each_keyframe_keeps_at_most_n_landmarks_and_they_are_its_best_observed(handover) -> None:
    full, capped = map_of(handover, None), map_of(handover, CAP)
    hosts_full = {}
    for pid in full.backend.landmark_ids():
        hosts_full.setdefault(full.backend._landmarks[pid][0], []).append(pid)
    kept = set(capped.backend.landmark_ids())
    n_targets = targets_per_patch(handover)
    over = 0
    for host, pids in hosts_full.items():
        mine = [p for p in pids if p in kept]
        assert len(mine) == min(CAP, len(pids)), (host, len(mine), len(pids))
        left = [p for p in pids if p not in kept]
        if left:  # no patch left out is observed in more frames than one kept
            assert max(n_targets[p] for p in left) <= min(n_targets[p] for p in mine), host
            over += 1
    assert over >= FRAMES // 2  # the cap did bind on most keyframes
    s = capped.backend.stats()
    assert s["patches_capped"] == len(full.backend.landmark_ids()) - len(kept) > 0


def test_the_capped_map_still_corrects_the_guesses(handover) -> None:
    guess = step_error(handover.guesses_wc, handover.poses_wc)
    capped = map_of(handover, CAP)
    poses = capped.keyframe_poses()
    assert set(poses) == set(handover.frame_ids)
    err = step_error(poses, handover.poses_wc)
    assert err <= 0.5 * guess, (err, guess)
    # and the graph it solves is smaller: at most CAP landmarks a keyframe (a third), and as the kept patches
    # are the long tracks, more than a third of the factors but well under all of them
    full = map_of(handover, None)
    assert capped.backend.sizes()["landmarks"] <= CAP * FRAMES < full.backend.sizes()["landmarks"]
    assert capped.backend.sizes()["factors"] <= 0.7 * full.backend.sizes()["factors"]
