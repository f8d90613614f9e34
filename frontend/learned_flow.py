"""The learned frontend's flow/weight measurement between two arbitrary images (DPV-SLAM's proximity edges).

Proximity loop closure re-projects old patches into a recent keyframe with the map's estimate and needs the
frontend to measure where they really are (`types.FlowEstimator`). DPV-SLAM measures such edges with the
update operator itself: each point becomes a patch of the source image's features, its predicted position in
the target is refined by `iterations` applications of correlation + update operator (no bundle adjustment:
the edge's own flow correction moves it), and the operator's confidence is the edge's weight.

The map worker sends grey images (what the classical detectors use); a grey image is given to the network
as three equal channels, as the frontend does for grey cameras (KITTI's image_0).
"""
from __future__ import annotations

import io
import os

import numpy as np
import torch
from torch import nn

from .correlation import LEVELS, correlation, patch_features, pyramid
from .learned import PIXEL_OFFSET, STRIDE, image_batch

ITERATIONS = 6  # update-operator applications per measurement (the frontend's init_iters order)
MAX_EDGES = 4096  # points measured per call (a proximity pair has a few hundred)


class LearnedFlowEstimator:
    """`FlowEstimator` by the update operator of a learned frontend's network (a plain object, so that it can
    be handed to the map worker process with its network)."""

    def __init__(self, net: nn.Module, device: str = "cpu", iterations: int = ITERATIONS,
                 threads: int | None = 1) -> None:
        self.net = net.to(device).eval()
        self.device = torch.device(device)
        self.iterations = int(iterations)
        self.threads = threads  # in the map worker process: the frontend has the other cores
        self._owner = os.getpid()  # inline (same process) the frontend's own thread setting stays
        self.P = int(net.net_config.patch_size)

    def __getstate__(self) -> dict:
        # to the map worker process as plain bytes: pickling the module itself would pass every parameter
        # tensor as a shared-memory file descriptor (multiprocessing refuses more than a few hundred)
        buf = io.BytesIO()
        torch.save({k: v.detach().cpu() for k, v in self.net.state_dict().items()}, buf)
        state = {k: v for k, v in self.__dict__.items() if k not in ("net", "device")}
        state.update(kind=self.net.kind, net_config=self.net.net_config.to_dict(), weights=buf.getvalue(),
                     device=str(self.device))
        return state

    def __setstate__(self, state: dict) -> None:
        from .weights import build_net

        state = dict(state)
        net = build_net(state.pop("kind"), state.pop("net_config"))
        net.load_state_dict(torch.load(io.BytesIO(state.pop("weights")), map_location="cpu", weights_only=True))
        device = torch.device(state.pop("device"))
        self.__dict__.update(state)
        self.device = device
        self.net = net.to(device).eval()

    def _features(self, image: np.ndarray):
        return self.net.extract(image_batch(image, self.device))

    def __call__(self, src: np.ndarray, dst: np.ndarray, pts: np.ndarray,
                 guess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pts = np.asarray(pts, float).reshape(-1, 2)
        guess = np.asarray(guess, float).reshape(-1, 2)
        if pts.shape != guess.shape:
            raise ValueError(f"flow estimator: {pts.shape[0]} points but {guess.shape[0]} guesses")
        if pts.shape[0] == 0:
            return np.zeros((0, 2)), np.zeros((0, 2))
        if pts.shape[0] > MAX_EDGES:
            raise ValueError(f"flow estimator: {pts.shape[0]} points in one call (at most {MAX_EDGES})")
        if self.threads and os.getpid() != self._owner and torch.get_num_threads() != self.threads:
            torch.set_num_threads(self.threads)
        with torch.no_grad():
            return self._measure(src, dst, pts, guess)

    def _measure(self, src: np.ndarray, dst: np.ndarray, pts: np.ndarray,
                 guess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fs, fd = self._features(src), self._features(dst)
        h, w = fs.fmap.shape[-2:]
        r = self.P // 2
        m = (pts - PIXEL_OFFSET) / STRIDE
        centre_src = np.clip(np.round(m), [r, r], [w - 1 - r, h - 1 - r])
        frac = m - centre_src  # the point's offset from the patch centre, carried over to the target
        xy_t = torch.as_tensor(centre_src, dtype=torch.float64, device=self.device)
        E = xy_t.shape[0]
        zeros = torch.zeros(E, dtype=torch.long, device=self.device)
        gmap = patch_features(fs.fmap, zeros, xy_t, self.P)
        ix, iy = xy_t[:, 0].long(), xy_t[:, 1].long()
        inp = fs.cmap[0][:, iy, ix].T
        levels = pyramid(fd.fmap, LEVELS)
        centre = torch.as_tensor((guess - PIXEL_OFFSET) / STRIDE - frac, dtype=torch.float32, device=self.device)
        d = torch.arange(-r, self.P - r, dtype=torch.float32, device=self.device)
        offs = torch.stack(torch.meshgrid(d, d, indexing="ij"), -1).flip(-1)  # [a, b] = (dx = b, dy = a)
        hidden = torch.zeros(E, inp.shape[1], device=self.device, dtype=inp.dtype)
        ii, jj, kk = zeros, zeros + 1, torch.arange(E, device=self.device)
        weight = torch.zeros(E, 2, device=self.device)
        for _ in range(self.iterations):
            coords = centre[:, None, None, :] + offs
            corr = correlation(gmap, levels, coords, zeros)
            hidden, delta, weight = self.net.update(hidden, inp, corr.to(inp.dtype), ii, jj, kk)
            centre = centre + delta.float()
        xy = (centre.double().cpu().numpy() + frac) * STRIDE + PIXEL_OFFSET
        wt = weight.float().cpu().numpy().astype(float)
        bad = ~np.isfinite(xy).all(axis=1)
        xy[bad], wt[bad] = np.nan, 0.0
        return xy, wt
