"""Correlation features against a brute-force reference, and the peak of a shifted copy at the shift."""
import torch

from dinovo_slam.frontend.correlation import correlation, patch_features, pyramid


def bilinear_zero(fmap: torch.Tensor, x: float, y: float) -> torch.Tensor:
    """Feature (C,) at (x, y): bilinear over the 4 integer neighbours, those outside the map are zero."""
    C, h, w = fmap.shape
    x0, y0 = int(torch.floor(torch.tensor(x))), int(torch.floor(torch.tensor(y)))
    fx, fy = x - x0, y - y0
    out = torch.zeros(C, dtype=fmap.dtype)
    for dx, dy, wt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, yi = x0 + dx, y0 + dy
        if 0 <= xi < w and 0 <= yi < h:
            out += wt * fmap[:, yi, xi]
    return out


def brute_force(gmap, maps, coords, jj, radius=3, levels=(1, 4)):
    E, C, P, _ = gmap.shape
    R = 2 * radius + 1
    out = torch.zeros(E, R, R, P, P, len(levels), dtype=gmap.dtype)
    for e in range(E):
        for li, lv in enumerate(levels):
            fm = maps[li][jj[e]]
            for a in range(P):
                for b in range(P):
                    x, y = (coords[e, a, b] / lv).tolist()
                    for oxi in range(R):
                        for oyi in range(R):
                            f = bilinear_zero(fm, x + oxi - radius, y + oyi - radius)
                            out[e, oxi, oyi, a, b, li] = (gmap[e, :, a, b] * f).sum()
    return out.reshape(E, -1)


def test_matches_brute_force_at_both_levels_including_borders():
    g = torch.Generator().manual_seed(0)
    maps = pyramid(torch.randn(2, 5, 12, 16, generator=g, dtype=torch.float64))
    E, P = 4, 3
    gmap = torch.randn(E, 5, P, P, generator=g, dtype=torch.float64)
    # fractional positions, one near the border so that part of the window falls off the map
    centre = torch.tensor([[3.3, 4.7], [10.5, 6.2], [0.4, 0.9], [14.8, 10.1]], dtype=torch.float64)
    offs = torch.stack(torch.meshgrid(torch.arange(-1.0, 2.0), torch.arange(-1.0, 2.0), indexing="ij"), -1)
    # patch pixels about 1 px apart (the shared-region path), the last edge zoomed 3x (window by window)
    spacing = torch.tensor([1.1, 0.9, 1.2, 3.0], dtype=torch.float64)[:, None, None, None]
    coords = centre[:, None, None, :] + offs.flip(-1).to(torch.float64)[None] * spacing
    jj = torch.tensor([0, 1, 1, 0])
    got = correlation(gmap, maps, coords, jj)
    assert got.shape == (E, 2 * 49 * P * P)
    ref = brute_force(gmap, maps, coords, jj)
    torch.testing.assert_close(got, ref, rtol=1e-9, atol=1e-9)
    # the frontend's layout: channels last, with an all-zero map that off-map samples read
    zmaps = [torch.cat([torch.zeros_like(m[:1]), m]).permute(0, 2, 3, 1).contiguous() for m in maps]
    got_z = correlation(gmap, zmaps, coords, jj + 1, channels_last=True, zero_slot=0)
    torch.testing.assert_close(got_z, ref, rtol=1e-9, atol=1e-9)


def test_chunking_does_not_change_the_result():
    g = torch.Generator().manual_seed(1)
    maps = pyramid(torch.randn(3, 8, 16, 20, generator=g))
    gmap = torch.randn(50, 8, 3, 3, generator=g)
    coords = torch.rand(50, 3, 3, 2, generator=g) * torch.tensor([20.0, 16.0])
    jj = torch.randint(0, 3, (50,), generator=g)
    a = correlation(gmap, maps, coords, jj)
    b = correlation(gmap, maps, coords, jj, chunk_bytes=1)  # one edge per chunk
    torch.testing.assert_close(a, b)


def test_shifted_copy_peaks_at_the_shift():
    """Target = source shifted by (+2, -1) px: the level-1 correlation of a patch placed at its source
    position peaks at offset (2, -1) for every patch pixel."""
    g = torch.Generator().manual_seed(2)
    src = torch.randn(1, 16, 24, 32, generator=g)
    src = src / src.norm(dim=1, keepdim=True)  # unit features: the self-match is the unique maximum
    sx, sy = 2, -1
    tgt = torch.roll(src, shifts=(sy, sx), dims=(2, 3))
    maps = pyramid(torch.cat([src, tgt]))
    xy = torch.tensor([[10, 8], [20, 14], [6, 12]])
    gmap = patch_features(maps[0], torch.zeros(3, dtype=torch.long), xy)
    offs = torch.stack(torch.meshgrid(torch.arange(-1, 2), torch.arange(-1, 2), indexing="ij"), -1).flip(-1)
    coords = (xy[:, None, None, :] + offs[None]).float()  # patch pixel (a, b) at (x + b - 1, y + a - 1)
    corr = correlation(gmap, maps, coords, torch.ones(3, dtype=torch.long)).reshape(3, 7, 7, 3, 3, 2)
    level1 = corr[..., 0].permute(0, 3, 4, 1, 2).reshape(3, 3, 3, 49)
    best = level1.argmax(-1)
    assert (best // 7 == sx + 3).all() and (best % 7 == sy + 3).all()
    torch.testing.assert_close(level1.amax(-1), torch.ones(3, 3, 3))


def test_patch_features_take_the_pixels_around_the_centre():
    fmap = torch.arange(2 * 5 * 6, dtype=torch.float32).reshape(1, 2, 5, 6)
    pf = patch_features(fmap, torch.zeros(2, dtype=torch.long), torch.tensor([[2, 2], [0, 0]]))
    torch.testing.assert_close(pf[0, 0], fmap[0, 0, 1:4, 1:4])
    assert pf[1, :, 0, :].abs().sum() == 0 and pf[1, :, :, 0].abs().sum() == 0  # off the map: zeros
    torch.testing.assert_close(pf[1, 1, 1:, 1:], fmap[0, 1, 0:2, 0:2])


def test_non_finite_coordinates_give_zeros():
    maps = pyramid(torch.randn(1, 4, 8, 8))
    coords = torch.full((1, 3, 3, 2), float("nan"))
    out = correlation(torch.randn(1, 4, 3, 3), maps, coords, torch.zeros(1, dtype=torch.long))
    assert torch.isfinite(out).all() and out.abs().sum() == 0
