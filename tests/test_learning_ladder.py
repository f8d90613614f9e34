"""The learning ladder's first rung, small: trained on one clip, the update operator's flow error on that clip
falls below half the untrained network's (its baseline). Plus the rank correlation the second rung reports."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dinovo_slam.config import load_config
from dinovo_slam.train.ladder import SMALLEST, along_flow_bias, flow_report, overfit, smallest_clip, spearman
from dinovo_slam.train.run import build_training_net, objective_config

SMALL = [*SMALLEST, "runtime.threads=1"]
STEPS = 80  # measured: 1.87 -> 0.38 px (4.9x) in 80 steps (learning_ladder.py overfit --smallest --ground-truth-poses)


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    cfg = load_config("train_cpu", SMALL)
    return cfg, smallest_clip(cfg, tmp_path_factory.mktemp("ladder"))


def test_overfitting_one_clip_halves_the_untrained_flow_error(clip):
    cfg, c = clip
    torch.manual_seed(0)
    torch.set_num_threads(1)
    net = build_training_net(cfg)
    obj = objective_config(cfg)
    res = overfit(net, c, obj, STEPS, lr=1e-3, every=STEPS, ground_truth_poses=True)
    # baseline: the same network before training, on the same clip and patch draw
    assert np.isfinite(res.start.final_epe) and res.start.edges > 50
    assert res.end.final_epe <= 0.5 * res.start.final_epe, res.as_dict()
    assert res.end.final_median <= 0.5 * res.start.final_median
    again = flow_report(net, [c], dataclasses.replace(obj, structure_only_steps=10**10))
    assert again.final_epe == pytest.approx(res.end.final_epe, rel=1e-6)  # the measure is deterministic


def test_spearman_rank_correlation_known_answers():
    a = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert spearman(a, a ** 3) == pytest.approx(1.0)
    assert spearman(a, -a) == pytest.approx(-1.0)
    assert spearman(np.array([1.0, 2.0, 2.0, 3.0]), np.array([1.0, 2.0, 2.0, 3.0])) == pytest.approx(1.0)  # ties
    assert np.isnan(spearman(a[:2], a[:2]))
    rng = np.random.default_rng(0)
    assert abs(spearman(rng.normal(size=5000), rng.normal(size=5000))) < 0.05  # independent samples


def test_along_flow_bias_measures_a_measurement_that_falls_short_of_its_flow():
    rng = np.random.default_rng(0)
    angle = rng.uniform(0, 2 * np.pi, 400)
    size = rng.uniform(1.0, 20.0, 400)
    flow = np.c_[np.cos(angle), np.sin(angle)] * size[:, None]
    across = np.c_[-np.sin(angle), np.cos(angle)]
    # 2 % short of every flow, plus a sideways error that must not count along it
    short = np.c_[-0.02 * flow + 0.3 * across, flow]
    b = along_flow_bias(short)
    assert b["edges"] == 400
    assert b["along_relative_mean"] == pytest.approx(-0.02, abs=1e-4)
    assert b["across_abs_median"] == pytest.approx(0.3, abs=1e-4)
    # an unbiased measurement (sideways error only) has none; lost edges (over 5 px) and still points are left out
    fair = np.c_[0.3 * across, flow]
    lost = np.array([[9.0, 0.0, 10.0, 0.0], [0.1, 0.0, 0.2, 0.0]])
    b = along_flow_bias(np.r_[fair, lost])
    assert b["edges"] == 400
    assert abs(b["along_relative_mean"]) < 1e-4
    # with weights: the mean the bundle adjustment sees (short edges weighted 3x as much as fair ones)
    both = np.r_[np.c_[short, np.full(400, 3.0)], np.c_[fair, np.ones(400)]]
    b = along_flow_bias(both)
    assert b["along_relative_mean"] == pytest.approx(-0.01, abs=1e-4)
    assert b["along_relative_weighted_mean"] == pytest.approx(-0.015, abs=1e-4)
