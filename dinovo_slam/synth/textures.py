"""Textures of the synthetic worlds: periodic 512x512 tiles in a mip-mapped atlas.

Every tile is periodic (procedural tiles by construction, photographs through the periodic-plus-smooth
decomposition), so a surface can repeat it without seams. Tiles live in one uint8 atlas that holds every
tile's mip chain with a periodic border; `TextureBank.sample` does trilinear lookups with `cv2.remap`.
Surfaces give texture coordinates in level-0 texels and a level of detail, so the colour of a surface point
does not shimmer from frame to frame (which would break photometric consistency and optical flow).
"""
from __future__ import annotations

import functools
import logging
import warnings

import cv2
import numpy as np
from scipy import fft as sfft

log = logging.getLogger(__name__)

TILE = 512  # texels per tile side (level 0)
_PAD = 2  # periodic border texels around every mip level in the atlas
_ATLAS_COLUMNS = 16  # tiles per atlas row (cv2.remap needs sources below 32767 pixels a side)
# Photographs that scikit-image bundles (no download); grey ones are coloured by the surface tint.
PHOTOS: tuple[str, ...] = (
    "astronaut", "coffee", "chelsea", "rocket", "brick", "grass", "gravel", "camera", "text", "coins",
    "moon", "page", "hubble_deep_field", "immunohistochemistry", "motorcycle",
)


# ----------------------------------------------------------------------------------------------- helpers

@functools.lru_cache(maxsize=64)
def _spectrum(n: int, beta: float, fmin: float, fmax: float, stretch: tuple[float, float]) -> np.ndarray:
    fy = np.fft.fftfreq(n)[:, None] * n * stretch[1]
    fx = np.fft.rfftfreq(n)[None, :] * n * stretch[0]
    f = np.hypot(fx, fy)
    with np.errstate(divide="ignore"):
        amp = np.where((f >= fmin) & (f <= fmax), f ** (-beta / 2.0), 0.0)
    amp = amp.astype(np.float32)
    amp.setflags(write=False)
    return amp


def spectral_noise(rng: np.random.Generator, n: int = TILE, beta: float = 2.0, fmin: float = 1.0,
                   fmax: float | None = None, stretch: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Periodic Gaussian noise with a power spectrum ~ 1/f^beta between fmin and fmax cycles per tile.

    `stretch` scales the (x, y) frequencies: (1, 4) gives streaks along x. Zero mean, unit std, float32.
    """
    amp = _spectrum(n, float(beta), float(fmin), float(n / 2 if fmax is None else fmax), tuple(stretch))
    spec = sfft.rfft2(rng.standard_normal((n, n), dtype=np.float32)) * amp
    out = sfft.irfft2(spec, s=(n, n)).astype(np.float32)
    out -= out.mean()
    out /= max(float(out.std()), 1e-12)
    return out


def palette(field: np.ndarray, colours: np.ndarray, contrast: float = 1.0) -> np.ndarray:
    """Map a zero-mean unit-std field through a colour ramp (K x 3 colours in [0, 1])."""
    t = 1.0 / (1.0 + np.exp(-contrast * field))  # (0, 1), smooth
    xs = np.linspace(0.0, 1.0, len(colours))
    return np.stack([np.interp(t, xs, colours[:, c]) for c in range(3)], axis=-1).astype(np.float32)


def periodic_component(img: np.ndarray) -> np.ndarray:
    """Moisan's periodic-plus-smooth decomposition: the periodic part of each channel (same size)."""
    img = img.astype(np.float64)
    chans = img[..., None] if img.ndim == 2 else img
    h, w = chans.shape[:2]
    q = np.arange(h)[:, None]
    r = np.arange(w)[None, :]
    denom = 2.0 * np.cos(2.0 * np.pi * q / h) + 2.0 * np.cos(2.0 * np.pi * r / w) - 4.0
    denom[0, 0] = 1.0
    out = np.empty_like(chans)
    for c in range(chans.shape[2]):
        u = chans[..., c]
        v = np.zeros_like(u)
        v[0, :] += u[-1, :] - u[0, :]
        v[-1, :] += u[0, :] - u[-1, :]
        v[:, 0] += u[:, -1] - u[:, 0]
        v[:, -1] += u[:, 0] - u[:, -1]
        s = sfft.fft2(v, workers=2) / denom
        s[0, 0] = 0.0
        out[..., c] = u - np.real(sfft.ifft2(s, workers=2))
    return out.reshape(img.shape)


def _wrap_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of a periodic tile (wrap-around borders)."""
    r = int(np.ceil(3 * sigma))
    padded = np.pad(img.astype(np.float32), ((r, r), (r, r)) + ((0, 0),) * (img.ndim - 2), mode="wrap")
    out = cv2.GaussianBlur(padded, (2 * r + 1, 2 * r + 1), sigma, borderType=cv2.BORDER_REFLECT)
    return out[r:-r, r:-r]


def _enhance(tile: np.ndarray, rng: np.random.Generator, amount: float = 0.6, grain: float = 0.035) -> np.ndarray:
    """Boost fine detail (unsharp mask) and add a faint periodic grain, so no area is flat."""
    tile = tile + amount * (tile - _wrap_blur(tile, 6.0))
    g = spectral_noise(rng, tile.shape[0], beta=0.8, fmin=24)
    return np.clip(tile + grain * g[..., None], 0.0, 1.0).astype(np.float32)


def _hex(*codes: str) -> np.ndarray:
    return np.array([[int(c[i:i + 2], 16) / 255.0 for i in (0, 2, 4)] for c in codes], np.float32)


# ------------------------------------------------------------------------------------------ photographs

@functools.lru_cache(maxsize=None)
def _photo(name: str) -> np.ndarray | None:
    """A bundled scikit-image picture as a periodic TILE x TILE RGB float tile (None if unavailable)."""
    try:
        import skimage.data as skd

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            img = skd.stereo_motorcycle()[0] if name == "motorcycle" else getattr(skd, name)()
    except Exception as exc:  # a trimmed scikit-image install: fall back to procedural tiles
        log.debug("scikit-image picture %s unavailable: %s", name, exc)
        return None
    img = np.asarray(img)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.ndim == 3:
        img = img[..., :3]
    h, w = img.shape[:2]
    side = min(h, w)
    y0, x0 = (h - side) // 2, (w - side) // 2
    img = img[y0:y0 + side, x0:x0 + side]
    img = cv2.resize(img, (TILE, TILE), interpolation=cv2.INTER_AREA if side > TILE else cv2.INTER_CUBIC)
    img = img.astype(np.float32) / 255.0
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    tile = periodic_component(img)
    tile = np.clip(tile, 0.0, 1.0).astype(np.float32)
    tile.setflags(write=False)
    return tile


# ----------------------------------------------------------------------------------- procedural tiles

def tex_asphalt(rng: np.random.Generator) -> np.ndarray:
    """Grey grain, stains, repair patches and cracks: textured at every scale from 1 cm to a tile."""
    n = TILE
    g = 0.31 + 0.06 * spectral_noise(rng, n, 2.5, 1, 12)
    g += 0.07 * spectral_noise(rng, n, 1.2, 8, 60)
    g += 0.08 * spectral_noise(rng, n, 0.3, 40)
    spots = np.zeros((n, n), np.float32)
    k = 6000
    signs = rng.choice([-1.0, 1.0], k) * rng.uniform(0.5, 1.0, k)
    np.add.at(spots, (rng.integers(0, n, k), rng.integers(0, n, k)), signs)
    g += 1.4 * _wrap_blur(spots, 0.8)
    yy, xx = np.mgrid[0:n, 0:n]
    for _ in range(3):  # repair patches (periodic rectangles)
        y0, x0 = rng.integers(0, n, 2)
        h, w = rng.integers(n // 10, n // 3, 2)
        inside = (((yy - y0) % n) < h) & (((xx - x0) % n) < w)
        g = np.where(inside, g + rng.choice([-1.0, 1.0]) * rng.uniform(0.04, 0.07), g)
    crack = np.abs(spectral_noise(rng, n, 2.8, 2, 40))
    g = np.where(crack < 0.025, g - 0.12, g)
    tint = np.array([1.0, 1.0, 1.06], np.float32) * rng.uniform(0.9, 1.1)
    return np.clip(g[..., None] * tint, 0, 1).astype(np.float32)


def _grid_tile(rng: np.random.Generator, rows: int, cols: int, offset_rows: bool, mortar: float,
               colours: np.ndarray, mortar_colour: np.ndarray, jitter: float) -> np.ndarray:
    """Bricks / slabs: `rows` x `cols` cells per tile, per-cell colour, mortar lines, noise."""
    n = TILE
    y = (np.arange(n) + 0.5) / n * rows
    row = np.floor(y).astype(int)
    x = (np.arange(n)[None, :] + 0.5) / n * cols + (0.5 * (row[:, None] % 2) if offset_rows else 0.0)
    col = np.floor(x).astype(int) % cols
    fy = (y - row)[:, None]
    fx = x - np.floor(x)
    cell = row[:, None] * cols + col
    cell_col = colours[rng.integers(0, len(colours), rows * cols)] * rng.uniform(1 - jitter, 1 + jitter,
                                                                                 (rows * cols, 1))
    img = cell_col[cell]
    mx = mortar * rows / cols  # keep the mortar width equal in both directions
    is_mortar = (fy < mortar) | (fx < mx)
    img = np.where(is_mortar[..., None], mortar_colour, img)
    img = img * (1.0 + 0.12 * spectral_noise(rng, n, 1.0, 6)[..., None])
    img = img * (1.0 + 0.08 * spectral_noise(rng, n, 0.3, 60)[..., None])
    return np.clip(img, 0, 1).astype(np.float32)


def tex_bricks(rng: np.random.Generator, style: int) -> np.ndarray:
    palettes = [
        (_hex("8e3b2a", "a34a32", "7a3324", "b5603f", "6b2f22"), _hex("c9c2b5")),
        (_hex("c9b68a", "b9a678", "d8c89c", "a89466", "e0d3ae"), _hex("6e6a62")),
        (_hex("6f737a", "858a90", "5d6167", "9a9ea3", "7b746d"), _hex("d6d1c8")),
    ]
    cols, mortar = palettes[style % len(palettes)]
    return _grid_tile(rng, rows=24, cols=8, offset_rows=True, mortar=0.12, colours=cols, mortar_colour=mortar,
                      jitter=0.12)


def tex_pavement(rng: np.random.Generator) -> np.ndarray:
    cols = _hex("9c9a94", "8d8b86", "aaa79f", "817f7a", "b3afa5")
    return _grid_tile(rng, rows=8, cols=8, offset_rows=False, mortar=0.05, colours=cols,
                      mortar_colour=_hex("4a4845"), jitter=0.1)


def tex_floor_tiles(rng: np.random.Generator) -> np.ndarray:
    a, b = _hex("d9d2c3", "3f4a5a")[rng.permutation(2)]
    n = TILE
    k = 4
    ij = (np.arange(n) * k // n)
    checker = ((ij[:, None] + ij[None, :]) % 2).astype(np.float32)[..., None]
    img = a * checker + b * (1 - checker)
    marble = spectral_noise(rng, n, 1.6, 2)
    img = img * (1.0 + 0.3 * marble[..., None]) + 0.07 * spectral_noise(rng, n, 0.5, 30)[..., None]
    f = (np.arange(n) * k % n) / n * 1.0
    grout = (f < 0.015)[:, None] | (f < 0.015)[None, :]
    img = np.where(grout[..., None], _hex("807a70")[0], img)
    return np.clip(img, 0, 1).astype(np.float32)


def tex_facade(rng: np.random.Generator, style: int) -> np.ndarray:
    """Two floors x two windows per tile: wall with noise, framed windows with reflections, sills."""
    n = TILE
    walls = _hex("c8b89a", "9aa3ab", "b07a5c", "d9d0c0", "7d8c7a", "a8927c", "e0c9a8", "8a7f8f")
    wall = walls[(style + rng.integers(0, len(walls))) % len(walls)] * rng.uniform(0.85, 1.1)
    img = np.broadcast_to(wall, (n, n, 3)).astype(np.float32).copy()
    img *= (1.0 + 0.10 * spectral_noise(rng, n, 1.4, 2)[..., None])
    img *= (1.0 + 0.07 * spectral_noise(rng, n, 0.3, 50)[..., None])
    cell = n // 2
    ww = int(cell * rng.uniform(0.40, 0.62))
    wh = int(cell * rng.uniform(0.45, 0.65))
    fr = max(4, int(cell * 0.035))
    frame_col = _hex("f0ece4", "3b3b3b", "6b4f3a", "d8d8d8")[rng.integers(0, 4)]
    glass_noise = spectral_noise(rng, n, 1.8, 1, stretch=(0.6, 1.6))
    yy, xx = np.mgrid[0:n, 0:n]
    for r in range(2):
        for c in range(2):
            x0 = c * cell + (cell - ww) // 2
            y0 = r * cell + int(cell * 0.22)
            img[y0 - fr:y0 + wh + fr, x0 - fr:x0 + ww + fr] = frame_col
            gy, gx = slice(y0, y0 + wh), slice(x0, x0 + ww)
            grad = 0.18 + 0.25 * (yy[gy, gx] - y0) / wh
            refl = grad + 0.12 * glass_noise[gy, gx] + 0.10 * ((xx[gy, gx] + yy[gy, gx] * 0.6) % 90 < 25)
            img[gy, gx] = np.clip(refl, 0, 1)[..., None] * _hex("8fa7bf")[0] * rng.uniform(0.8, 1.2)
            mid = x0 + ww // 2  # mullion
            img[gy, mid - fr // 2:mid + fr // 2 + 1] = frame_col
            img[y0 + wh + fr:y0 + wh + 3 * fr, x0 - 2 * fr:x0 + ww + 2 * fr] = frame_col * 0.8  # sill
        band = r * cell + cell - fr * 2  # floor band
        img[band:band + fr * 2] *= 0.75
    return np.clip(img, 0, 1).astype(np.float32)


def tex_cells(rng: np.random.Generator, grid: int = 10) -> np.ndarray:
    """Stones: periodic cellular (Worley) pattern, one jittered point per grid cell, dark joints."""
    n = TILE
    ij = np.stack(np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij"), -1)
    pts = (ij + rng.uniform(0.1, 0.9, (grid, grid, 2))) * (n / grid)  # (gy, gx, 2) as (y, x)
    cell_id = np.arange(grid * grid).reshape(grid, grid)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32) + 0.5
    cy, cx = (yy * grid / n).astype(int), (xx * grid / n).astype(int)
    d1 = np.full((n, n), np.inf, np.float32)
    d2 = np.full((n, n), np.inf, np.float32)
    best = np.zeros((n, n), np.int64)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            gy, gx = cy + dy, cx + dx
            p = pts[gy % grid, gx % grid]
            py = p[..., 0] + np.floor_divide(gy, grid) * n
            px = p[..., 1] + np.floor_divide(gx, grid) * n
            d = np.hypot(yy - py, xx - px)
            closer = d < d1
            d2 = np.where(closer, d1, np.minimum(d2, d))
            best = np.where(closer, cell_id[gy % grid, gx % grid], best)
            d1 = np.where(closer, d, d1)
    cols = palette(rng.standard_normal(grid * grid), _hex("5b5248", "8b7d6b", "a89c88", "6f6a60", "b7ab95"))
    img = cols[best]
    img = img * np.clip((d2 - d1) / 6.0, 0.35, 1.0)[..., None]
    img = img * (1.0 + 0.12 * spectral_noise(rng, n, 0.6, 20)[..., None])
    return np.clip(img, 0, 1).astype(np.float32)


def tex_wood(rng: np.random.Generator) -> np.ndarray:
    n = TILE
    streak = spectral_noise(rng, n, 1.5, 1, stretch=(0.08, 1.0))
    rings = np.sin(2 * np.pi * (np.arange(n)[:, None] / n * 24 + 1.5 * streak))
    f = 0.8 * rings + 0.6 * streak + 0.35 * spectral_noise(rng, n, 0.5, 30)
    img = palette(f, _hex("4a2c17", "7b4a26", "a06a3a", "c18a55"), contrast=1.3)
    plank = (np.arange(n) % (n // 6) < 3)[:, None]  # plank joints along x
    img = np.where(plank[..., None], img * 0.45, img)
    return img.astype(np.float32)


def tex_wallpaper(rng: np.random.Generator) -> np.ndarray:
    n = TILE
    yy, xx = np.mgrid[0:n, 0:n] / n * 2 * np.pi
    k1, k2, k3 = rng.integers(6, 14, 3)
    motif = np.sin(k1 * xx) * np.sin(k1 * yy) + 0.6 * np.sin(k2 * (xx + yy)) + 0.4 * np.cos(k3 * (xx - 2 * yy))
    f = motif + 0.6 * spectral_noise(rng, n, 1.0, 10)
    cols = [_hex("e8dcc0", "a35b47", "3f5e5a"), _hex("d7e3e8", "4c6a8c", "c08b3e"), _hex("efe6d2", "6f8f5a",
                                                                                          "7a3d5c")]
    img = palette(f, cols[rng.integers(0, 3)], contrast=1.5)
    return img.astype(np.float32)


def tex_fbm_colour(rng: np.random.Generator, style: int) -> np.ndarray:
    n = TILE
    f = 0.8 * spectral_noise(rng, n, 2.2, 1) + 0.5 * spectral_noise(rng, n, 1.2, 8) + 0.35 * spectral_noise(
        rng, n, 0.4, 40)
    pals = [_hex("2e4a62", "6a8caf", "e3c58a", "b5523b"), _hex("3b3a30", "7c8a4a", "c9c08f", "e8e2d0"),
            _hex("5a2a3a", "b0576b", "f0c8a0", "70a0a8"), _hex("202830", "506070", "a0a8a0", "e0d8c0")]
    return palette(f, pals[style % len(pals)], contrast=1.6)


def tex_leaves(rng: np.random.Generator) -> np.ndarray:
    n = TILE
    img = np.zeros((n, n, 3), np.float32) + _hex("1e3516")[0]
    acc = np.zeros((n, n), np.float32)
    k = 2500
    np.add.at(acc, (rng.integers(0, n, k), rng.integers(0, n, k)), rng.uniform(0.5, 1.0, k))
    blobs = _wrap_blur(acc, 2.2) * 25.0
    f = blobs + 0.6 * spectral_noise(rng, n, 1.0, 4) + 0.4 * spectral_noise(rng, n, 0.3, 60)
    img = palette(f - f.mean(), _hex("102010", "2f5a22", "6d9a3a", "c8d27a"), contrast=1.4)
    return img.astype(np.float32)


def tex_paint(rng: np.random.Generator) -> np.ndarray:
    """Near-white road paint with wear."""
    n = TILE
    f = 0.9 - 0.08 * np.abs(spectral_noise(rng, n, 1.0, 4)) + 0.05 * spectral_noise(rng, n, 0.3, 50)
    return np.clip(np.repeat(f[..., None], 3, 2) * _hex("f4f1e6")[0], 0, 1).astype(np.float32)


def tex_detail(rng: np.random.Generator) -> np.ndarray:
    """Grey modulation texture (mean ~0.5) layered over every surface at a small metric scale."""
    n = TILE
    f = 0.7 * spectral_noise(rng, n, 1.0, 4) + 0.5 * spectral_noise(rng, n, 0.2, 40)
    g = 0.5 + 0.18 * f
    return np.clip(np.repeat(g[..., None], 3, 2), 0, 1).astype(np.float32)


def tex_sky(rng: np.random.Generator) -> np.ndarray:
    """Cloud field (grey, mean ~0.5), sampled by viewing direction."""
    n = TILE
    f = spectral_noise(rng, n, 2.4, 1, stretch=(0.5, 1.5)) + 0.25 * spectral_noise(rng, n, 0.8, 20)
    c = 1.0 / (1.0 + np.exp(-2.0 * (f - 0.3)))
    return np.repeat(c[..., None], 3, 2).astype(np.float32)


# --------------------------------------------------------------------------------------- texture bank

class TextureBank:
    """Named periodic tiles; after `build()`, trilinear sampling from a mip-mapped uint8 atlas."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self._tiles: list[np.ndarray] = []
        self.levels = int(np.log2(TILE)) + 1
        self._atlas: np.ndarray | None = None

    def add(self, name: str, tile: np.ndarray) -> int:
        if tile.shape != (TILE, TILE, 3):
            raise ValueError(f"texture {name}: expected {TILE}x{TILE}x3, got {tile.shape}")
        if name in self.names:
            raise ValueError(f"texture {name} added twice")
        self.names.append(name)
        self._tiles.append(np.clip(tile, 0.0, 1.0).astype(np.float32))
        return len(self.names) - 1

    def index(self, name: str) -> int:
        return self.names.index(name)

    def __contains__(self, name: str) -> bool:
        return name in self.names

    def __len__(self) -> int:
        return len(self.names)

    def build(self) -> None:
        """Lay every tile's mip chain into one atlas, each level with a periodic border."""
        n_tex = len(self._tiles)
        cell_w = TILE + 2 * _PAD
        heights = [(TILE >> lev) + 2 * _PAD for lev in range(self.levels)]
        cell_h = sum(heights)
        n_rows = (n_tex + _ATLAS_COLUMNS - 1) // _ATLAS_COLUMNS
        n_cols = (n_tex + n_rows - 1) // n_rows
        atlas = np.zeros((n_rows * cell_h, n_cols * cell_w, 3), np.uint8)
        grey = np.zeros((n_rows * cell_h, n_cols * cell_w), np.uint8)
        self._offx = np.zeros((n_tex, self.levels), np.float32)
        self._offy = np.zeros((n_tex, self.levels), np.float32)
        for t, tile in enumerate(self._tiles):
            x0 = (t % n_cols) * cell_w
            y0 = (t // n_cols) * cell_h
            level = tile
            for lev in range(self.levels):
                p = level.shape[0]
                padded = np.pad(level * np.float32(255.0), ((_PAD, _PAD), (_PAD, _PAD), (0, 0)), mode="wrap")
                window = (slice(y0, y0 + p + 2 * _PAD), slice(x0, x0 + p + 2 * _PAD))
                atlas[window] = np.rint(padded).astype(np.uint8)
                grey[window] = np.rint(padded.mean(axis=2)).astype(np.uint8)
                self._offx[t, lev] = x0 + _PAD
                self._offy[t, lev] = y0 + _PAD
                y0 += heights[lev]
                if p > 1:  # exact periodic 2x2 box filter
                    level = 0.25 * (level[0::2, 0::2] + level[1::2, 0::2] + level[0::2, 1::2] + level[1::2, 1::2])
        self._atlas = atlas
        self._atlas_grey = grey
        self._scale = np.array([1.0 / (1 << lev) for lev in range(self.levels)], np.float32)
        # atlas position of texel (0, 0) of tile t at level l: (tex_x[t], tex_y[t] + level_y[l]), less the
        # half-texel shift of x_l = (u + .5) s - .5
        self._tex_x = self._offx[:, 0] - np.float32(0.5)
        self._tex_y = self._offy[:, 0] - np.float32(0.5)
        self._level_y = self._offy[0] - self._offy[0, 0]

    def sample(self, tex: np.ndarray, u: np.ndarray, v: np.ndarray, lod: np.ndarray,
               grey: bool = False) -> np.ndarray:
        """Trilinear colour of tiles `tex` at level-0 texel coordinates (u, v) and level of detail `lod`.

        Returns planar float32 in [0, 1]: (3, M) RGB, or (M,) grey (the channel mean) with `grey`.
        """
        if self._atlas is None:
            raise RuntimeError("TextureBank.build() was not called")
        m = int(np.size(tex))
        if m == 0:
            return np.zeros((0,) if grey else (3, 0), np.float32)
        lod = np.clip(np.asarray(lod, np.float32), np.float32(0.0), np.float32(self.levels - 1))
        l0 = lod.astype(np.int64)  # floor (lod >= 0)
        frac = lod - l0
        l1 = np.minimum(l0 + 1, self.levels - 1)
        # wrap once at level 0: a tile period there is a whole number of periods at every level, and the
        # atlas border covers the -0.5 texel shift of coarser levels
        inv = np.float32(1.0 / TILE)
        u = np.asarray(u, np.float32)
        v = np.asarray(v, np.float32)
        u0 = u - np.floor(u * inv) * np.float32(TILE) + np.float32(0.5)
        v0 = v - np.floor(v * inv) * np.float32(TILE) + np.float32(0.5)
        tex = np.asarray(tex, np.int64)
        ox = self._tex_x[tex]  # every level of a tile shares its atlas column
        oy = self._tex_y[tex]
        cols = 1024
        rows = (2 * m + cols - 1) // cols
        mx = np.zeros(rows * cols, np.float32)
        my = np.zeros(rows * cols, np.float32)
        for part, lev in ((slice(0, m), l0), (slice(m, 2 * m), l1)):
            scale = self._scale[lev]
            np.multiply(u0, scale, out=mx[part])
            mx[part] += ox
            np.multiply(v0, scale, out=my[part])
            my[part] += oy
            my[part] += self._level_y[lev]
        atlas = self._atlas_grey if grey else self._atlas
        out = cv2.remap(atlas, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        planes = [out.ravel()] if grey else [p.ravel() for p in cv2.split(out)]
        res = np.empty((len(planes), m), np.float32)
        k = np.float32(1.0 / 255.0)
        for c, p in enumerate(planes):
            a = p[:m].astype(np.float32)
            b = p[m:2 * m].astype(np.float32)
            b -= a
            b *= frac
            a += b
            np.multiply(a, k, out=res[c])
        return res[0] if grey else res


@functools.lru_cache(maxsize=2)
def standard_bank(seed: int) -> TextureBank:
    """Procedural tiles drawn from `seed` plus the bundled photographs (detail-enhanced).

    Cached: a built bank is read-only, and worlds of the same seed share it.
    """
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 7919])
    bank = TextureBank()
    bank.add("asphalt", tex_asphalt(rng))
    bank.add("pavement", tex_pavement(rng))
    bank.add("floor_tiles", tex_floor_tiles(rng))
    for i in range(3):
        bank.add(f"bricks{i}", tex_bricks(rng, i))
    for i in range(6):
        bank.add(f"facade{i}", tex_facade(rng, i))
    bank.add("stone", tex_cells(rng))
    bank.add("wood", tex_wood(rng))
    bank.add("wallpaper0", tex_wallpaper(rng))
    bank.add("wallpaper1", tex_wallpaper(rng))
    for i in range(4):
        bank.add(f"fbm{i}", tex_fbm_colour(rng, i))
    bank.add("leaves", tex_leaves(rng))
    bank.add("paint", tex_paint(rng))
    bank.add("detail0", tex_detail(rng))
    bank.add("detail1", tex_detail(rng))
    bank.add("sky", tex_sky(rng))
    for name in PHOTOS:
        tile = _photo(name)
        if tile is None:  # keep the bank's names stable: a procedural stand-in
            tile = tex_fbm_colour(rng, len(bank))
        else:
            tile = _enhance(tile, rng)
        bank.add("photo_" + name, tile)
    bank.build()
    return bank
