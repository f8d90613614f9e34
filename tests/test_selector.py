"""The adaptive patch selector on constructed prior maps with known answers."""
import torch

from dinovo_slam.frontend.selector import cell_maxima, select_patches


def test_cell_maxima_finds_each_cells_peak():
    prior = torch.zeros(8, 8)
    prior[1, 2] = 5.0  # cell (0, 0)
    prior[2, 6] = 3.0  # cell (0, 1)
    prior[7, 0] = 4.0  # cell (1, 0)
    prior[5, 5] = 1.0  # cell (1, 1)
    scores, flat = cell_maxima(prior, 4)
    assert scores.tolist() == [5.0, 3.0, 4.0, 1.0]
    assert flat.tolist() == [1 * 8 + 2, 2 * 8 + 6, 7 * 8 + 0, 5 * 8 + 5]


def test_cell_maxima_with_partial_border_cells():
    prior = torch.zeros(5, 7)
    prior[4, 6] = 2.0  # lies in the bottom-right partial cell
    scores, flat = cell_maxima(prior, 4)
    assert scores.numel() == 4
    assert flat[scores.argmax()].item() == 4 * 7 + 6


def test_adaptive_selects_top_n_sorted_in_full_resolution_pixels():
    prior = torch.zeros(8, 8)
    prior[1, 2], prior[2, 6], prior[7, 0], prior[5, 5] = 5.0, 3.0, 4.0, 1.0
    xy = select_patches(prior, num=3, cell=4, mode="adaptive", stride=4)
    # best first: (row 1, col 2), (row 7, col 0), (row 2, col 6); centre of a 4x4 block = 4*u + 1.5
    assert xy.tolist() == [[2 * 4 + 1.5, 1 * 4 + 1.5], [0 * 4 + 1.5, 7 * 4 + 1.5], [6 * 4 + 1.5, 2 * 4 + 1.5]]


def test_adaptive_respects_validity_mask_and_drops_zero_cells():
    prior = torch.ones(8, 8)
    prior[0, 0] = 10.0
    valid = torch.ones(8, 8, dtype=torch.bool)
    valid[:4, :4] = False  # the paper's [D > 0]: the best pixel is masked out
    valid[4:, 4:] = False  # a whole cell masked: it offers nothing
    xy = select_patches(prior, num=10, cell=4, mode="adaptive", stride=1, valid=valid)
    assert len(xy) == 2
    assert not any(x < 4 and y < 4 for x, y in xy.tolist())


def test_grid_and_random_modes_stay_inside_valid_region_and_are_seeded():
    prior = torch.rand(16, 16)
    valid = torch.zeros(16, 16, dtype=torch.bool)
    valid[:, 8:] = True
    for mode in ("grid", "random"):
        a = select_patches(prior, 6, 4, mode=mode, stride=1, valid=valid, generator=torch.Generator().manual_seed(1))
        b = select_patches(prior, 6, 4, mode=mode, stride=1, valid=valid, generator=torch.Generator().manual_seed(1))
        assert torch.equal(a, b)
        assert len(a) > 0 and (a[:, 0] >= 8).all()
