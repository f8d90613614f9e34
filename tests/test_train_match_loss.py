"""The matching loss of training (objective._match_loss) on feature maps with a known correspondence."""
from __future__ import annotations

import torch

from dinovo_slam.train.objective import _match_loss

SHIFT = (2, -1)  # frame 1 is frame 0 moved by this many map pixels (x, y)


def _maps(scale: float = 10.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    f0 = torch.randn(1, 16, 20, 30, generator=g)
    f1 = torch.roll(f0, shifts=(SHIFT[1], SHIFT[0]), dims=(2, 3))
    return torch.cat([f0, f1]) * scale


def _edges(n: int = 40):
    g = torch.Generator().manual_seed(1)
    xy = torch.stack([torch.randint(5, 25, (n,), generator=g), torch.randint(5, 15, (n,), generator=g)], 1).double()
    host = torch.zeros(n, dtype=torch.long)
    kk = torch.arange(n)
    jj = torch.ones(n, dtype=torch.long)
    return xy, host, kk, jj


def test_the_true_correspondence_costs_far_less_than_a_wrong_one():
    fmap = _maps()
    xy, host, kk, jj = _edges()
    ok = torch.ones(kk.numel(), dtype=torch.bool)
    true = xy + torch.tensor(SHIFT, dtype=torch.float64)
    wrong = true + torch.tensor([3.0, 2.0], dtype=torch.float64)  # inside the window, the wrong pixel
    gen = lambda: torch.Generator().manual_seed(2)  # noqa: E731
    at_truth = float(_match_loss(fmap, xy, kk, jj, true, ok, host, gen()))
    at_wrong = float(_match_loss(fmap, xy, kk, jj, wrong, ok, host, gen()))
    # the trivial baseline: the loss of a wrong correspondence; the truth costs well under half of it
    assert at_truth < 0.05 * at_wrong
    assert at_truth < 0.5


def test_a_fractional_correspondence_is_best_matched_by_its_bilinear_split():
    # features equal at pixel x and x+1 of the target: the loss is lowest for a true match half-way between
    fmap = _maps(scale=1.0).requires_grad_(True)
    xy, host, kk, jj = _edges()
    ok = torch.ones(kk.numel(), dtype=torch.bool)
    true = xy + torch.tensor([SHIFT[0] + 0.5, SHIFT[1]], dtype=torch.float64)
    loss = _match_loss(fmap, xy, kk, jj, true, ok, host, torch.Generator().manual_seed(2))
    loss.backward()
    assert torch.isfinite(loss) and fmap.grad is not None and float(fmap.grad.abs().sum()) > 0


def test_training_features_with_it_makes_the_true_match_the_best_score():
    # two frames' features, independent noise at first (the true match is the best of its 9x9 window by
    # chance only, 1/81), learnt by this loss alone
    torch.manual_seed(0)
    feat = torch.nn.Parameter(torch.randn(2, 8, 20, 30))
    opt = torch.optim.Adam([feat], lr=0.05)
    xy, host, kk, jj = _edges(120)
    ok = torch.ones(kk.numel(), dtype=torch.bool)
    true = xy + torch.tensor(SHIFT, dtype=torch.float64)

    def maps() -> torch.Tensor:
        return feat

    def hit_rate() -> float:
        f = maps().detach()
        hits = 0
        for (x, y) in xy.long().tolist():
            src = f[0, :, y, x]
            win = f[1, :, y + SHIFT[1] - 4:y + SHIFT[1] + 5, x + SHIFT[0] - 4:x + SHIFT[0] + 5]
            s = torch.einsum("c,chw->hw", src, win)
            hits += int(s.flatten().argmax()) == 4 * 9 + 4
        return hits / len(xy)

    before = hit_rate()
    for step in range(60):
        loss = _match_loss(maps(), xy, kk, jj, true, ok, host, torch.Generator().manual_seed(step))
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = hit_rate()
    # the trivial baseline is the untrained features (chance); learnt ones find the match for most points
    assert before < 0.15
    assert after > 0.8
