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


def test_adaptive_masks_non_positive_depth_before_taking_cell_maxima():
    """W' = W * [D > 0]: a cell whose best prior lies where D <= 0 gives its best remaining pixel."""
    prior = torch.zeros(4, 8)
    prior[1, 1], prior[2, 2] = 0.9, 0.4  # left cell: best at (1, 1), runner-up at (2, 2)
    prior[0, 5] = 0.7  # right cell
    depth = torch.ones(4, 8)
    depth[1, 1] = 0.0  # no depth at the left cell's best pixel
    depth[0, 5] = -1.0  # negative: masked too -> the right cell is empty (everything else is zero)
    xy = select_patches(prior, num=5, cell=4, mode="adaptive", stride=1, valid=depth > 0)
    assert xy.tolist() == [[2.0, 2.0]]


def test_adaptive_keeps_exactly_top_n_of_the_cell_maxima():
    g = torch.Generator().manual_seed(0)
    prior = torch.rand(32, 48, generator=g)
    scores, flat = cell_maxima(prior, 8)
    best = flat[torch.argsort(scores, descending=True)[:10]]
    xy = select_patches(prior, num=10, cell=8, mode="adaptive", stride=1)
    assert (xy[:, 1] * 48 + xy[:, 0]).long().tolist() == best.tolist()
    assert len(xy) == 10


def test_grid_gives_one_valid_pixel_per_cell():
    valid = torch.zeros(16, 16, dtype=torch.bool)
    valid[3, 2] = True  # cell (0, 0): a single valid pixel, which must be the one chosen
    valid[8:, 8:] = True  # cell (1, 1) fully valid; cells (0, 1), (1, 0) empty
    for seed in range(5):
        xy = select_patches(torch.zeros(16, 16), num=10, cell=8, mode="grid", stride=1, valid=valid,
                            generator=torch.Generator().manual_seed(seed))
        cells = sorted((int(y) // 8, int(x) // 8) for x, y in xy.tolist())
        assert cells == [(0, 0), (1, 1)]
        assert [2.0, 3.0] in xy.tolist()
    # different seeds pick different pixels of the full cell
    picks = {tuple(select_patches(torch.zeros(16, 16), 10, 8, mode="grid", stride=1, valid=valid,
                                  generator=torch.Generator().manual_seed(s)).tolist()[0]) for s in range(8)}
    assert len(picks) > 2


def test_random_mode_gives_distinct_valid_pixels():
    valid = torch.rand(12, 12, generator=torch.Generator().manual_seed(3)) > 0.5
    xy = select_patches(torch.zeros(12, 12), num=20, cell=4, mode="random", stride=1, valid=valid,
                        generator=torch.Generator().manual_seed(4))
    flat = (xy[:, 1] * 12 + xy[:, 0]).long()
    assert len(xy) == 20 and flat.unique().numel() == 20
    assert valid.flatten()[flat].all()


def test_the_adaptive_selector_gives_at_most_one_patch_a_cell_and_says_when_that_is_short():
    """cpu_tiny's 80x24 map in 8-pixel cells has 30 cells: 32 patches asked, 30 given (one per cell), and the
    shortfall is named; with 4-pixel cells (120) there is none. Random selection is not bound by cells."""
    from dinovo_slam.frontend.selector import capacity_shortfall, cell_count

    g = torch.Generator().manual_seed(0)
    prior = torch.rand(24, 80, generator=g) + 0.1
    assert cell_count(24, 80, 8) == 30
    assert select_patches(prior, 32, 8, mode="adaptive").shape[0] == 30
    assert select_patches(prior, 32, 4, mode="adaptive").shape[0] == 32
    assert select_patches(prior, 32, 8, mode="random", generator=g).shape[0] == 32
    why = capacity_shortfall(24, 80, 8, 32)
    assert why is not None and "30" in why and "selector_cell" in why
    assert capacity_shortfall(24, 80, 4, 32) is None
    assert cell_count(25, 81, 8) == 4 * 11  # partial border cells count
