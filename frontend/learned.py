"""The learned frontend: DINO-VO (`frontend.kind=dinovo`) and DPVO (`frontend.kind=dpvo`) on the shared
patch graph, window bundle adjustment and backend hand-over.

Each new frame (DPVO's streaming loop, dpvo/dpvo.py):
1. extract matching / context features (and, for DINO-VO, inverse depth and the prior weight map) at 1/4
   resolution; the frontend works in that resolution with intrinsics scaled to match (pixel-centre
   convention: map pixel u is image pixel 4u + 1.5, as the selector has it);
2. select patches: adaptive (prior weight x [D > 0], n x n cell maxima, top N) or random (DPVO);
3. before initialisation, keep the frame only if the update operator's median flow from the previous
   keyframe reaches `init_min_flow` (DPVO's motion probe); patches start at inverse depth 0.5;
4. link the new frame with the patches of the last `patch_lifetime` keyframes and its own patches back to
   them; once `init_frames` keyframes exist run `init_iters` updates, afterwards `update_iters` per frame:
   correlation -> update operator (flow correction, weight) -> bundle adjustment over the window;
5. drop a redundant keyframe (mean flow between its neighbours below `keyframe_thresh`, measured at 1/4
   resolution like DPVO), and freeze the patches whose host left the removal window into a FactorBatch
   (converted to full-resolution pixels) for the backend.
"""
from __future__ import annotations

import contextlib
import logging
import time

import numpy as np
import torch
from torch import nn

from dinovo_slam.config import FrontendConfig
from dinovo_slam.hardware import uses_bfloat16
from dinovo_slam.types import FactorBatch, Frame, Intrinsics

from .ba import bundle_adjust
from .correlation import LEVELS, correlation, patch_features, pyramid
from .geometry_np import damped_linear_motion, inv_pose
from .learned_graph import ZERO_SLOT, FeatureStore, LearnedPatchGraph
from .projective import transform_and_project, unproject_patches
from .selector import capacity_shortfall, select_patches
from .window_outputs import WindowOutputs

log = logging.getLogger("dinovo_slam.frontend")

STRIDE = 4  # feature maps are at 1/4 resolution
PIXEL_OFFSET = (STRIDE - 1) / 2.0  # map pixel u <-> image pixel STRIDE * u + PIXEL_OFFSET
INIT_INV_DEPTH = 0.5  # DINO-VO: every patch inverse depth during initialisation
PRIOR_SCALE_FRAMES = 2  # the depth prior is rescaled against the patches of the last two keyframes
DPVO_DEPTH_FRAMES = 3  # DPVO: new patches take the median inverse depth of the last three keyframes
FLOW_BETA = 0.5  # DPVO's keyframe flow: mean of the full flow and the translation-only flow
MIN_INV_DEPTH, MAX_INV_DEPTH = 1e-4, 10.0  # the bundle adjuster's clamp
BA_DTYPE = torch.float64  # poses and depths in double: float32 loses depth precision over a window
STAGES = ("backbone", "heads", "selector", "correlation", "update", "ba", "total")


def image_batch(image: np.ndarray, device: torch.device) -> torch.Tensor:
    """One uint8 image (HxWx3, or HxW grey: three equal channels) as the network's (1, 3, H, W) float input."""
    img = torch.from_numpy(np.ascontiguousarray(image))
    if img.ndim == 2:
        img = img[..., None].expand(*img.shape, 3)
    return img.permute(2, 0, 1)[None].to(device, torch.float32)


class LearnedFrontend(WindowOutputs):
    def __init__(self, cfg: FrontendConfig, intrinsics: Intrinsics, device: str = "cpu", seed: int = 0,
                 net: nn.Module | None = None) -> None:
        if net is None:
            raise ValueError("LearnedFrontend needs a network (see frontend.learned.weights)")
        self.cfg = cfg
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        ncfg = net.net_config
        self.P = int(ncfg.patch_size)
        self.amp = uses_bfloat16(cfg.learned.dtype, self.device.type)
        self.feature_dtype = torch.bfloat16 if self.amp else torch.float32
        self.K = intrinsics.scaled(1.0 / STRIDE, 1.0 / STRIDE).as_array()
        self.K_t = torch.as_tensor(self.K, dtype=BA_DTYPE, device=self.device)
        self.graph = LearnedPatchGraph(ncfg.match_dim, ncfg.context_dim, self.P, self.device, self.feature_dtype)
        self.store = FeatureStore()
        self.generator = torch.Generator().manual_seed(seed)
        self.has_prior = net.kind == "dinovo"
        self.selector = cfg.selector if self.has_prior else "random"
        if not self.has_prior and cfg.selector != "random":
            log.info("frontend.kind=%s has no prior weight map: patches are selected at random", cfg.kind)
        self.initialized = False
        self.image_size: tuple[int, int] | None = None
        self.nonkey: dict[int, tuple[int, np.ndarray]] = {}
        self.order: list[int] = []
        self.timings = {k: 0.0 for k in STAGES}
        self.refused_steps = 0
        self.updates = 0
        self.warned_depth = False
        self.warned_cells = False  # the selector's cells fewer than patches_per_frame (said once)
        self.frozen_edges = 0
        self.edges_updated = 0

    def flow_estimator(self):
        """The update operator measuring flow between two arbitrary images (proximity loop closure); a CPU
        copy of the network when the frontend runs on a GPU (the map worker process runs on the CPU)."""
        import copy

        from .learned_flow import LearnedFlowEstimator

        net = self.net if self.device.type == "cpu" else copy.deepcopy(self.net).cpu()
        return LearnedFlowEstimator(net, "cpu")

    # --- the per-frame loop --------------------------------------------------------------------------
    def track(self, frame: Frame) -> FactorBatch:
        t0 = time.perf_counter()
        with torch.no_grad():
            batch = self._track(frame)
        self.timings["total"] += time.perf_counter() - t0
        return batch

    def _track(self, frame: Frame) -> FactorBatch:
        fid = frame.index
        self._check_size(frame)
        self.order.append(fid)
        fmap, cmap, idepth, prior = self._extract(frame.image)
        xy, gmap, imap, pred = self._select(fmap, cmap, idepth, prior)
        maps = [m[0] for m in pyramid(fmap[None], LEVELS)]
        g = self.graph
        if not g.keyframes:
            self._add_keyframe(fid, np.eye(4), frame.image, maps, xy, gmap, imap, pred)
            return FactorBatch.empty()
        prev = g.keyframes[-1]
        if not self.initialized:
            self.store.add(fid, maps)
            if self._motion_probe(prev, fid) < self.cfg.learned.init_min_flow:
                self.store.drop(fid)  # too little motion: not a keyframe
                self.nonkey[fid] = (prev, np.eye(4))
                return FactorBatch.empty()
        self._add_keyframe(fid, self._predict_pose(), frame.image, maps, xy, gmap, imap, pred)
        if not self.initialized:
            if len(g.keyframes) >= self.cfg.init_frames:
                self.initialized = True
                for _ in range(self.cfg.init_iters):
                    self._update(first_free=1)  # every initial keyframe but the first moves
                log.info("initialised at frame %d with %d keyframes", fid, len(g.keyframes))
            return FactorBatch.empty()
        for _ in range(self.cfg.update_iters):
            self._update()
        self._keyframe_removal()
        return self._freeze_old()

    def _check_size(self, frame: Frame) -> None:
        size = (frame.image.shape[1], frame.image.shape[0])
        if self.image_size is None:
            self.image_size = size
        elif size != self.image_size:
            raise ValueError(f"frame {frame.index} ({frame.name}): size {size} differs from the sequence's "
                             f"{self.image_size}")

    # --- features and patches --------------------------------------------------------------------------
    def _autocast(self):
        if not self.amp:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)

    def _tick(self, stage: str, t0: float) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)  # stage timings, not kernel launch times
        t1 = time.perf_counter()
        self.timings[stage] += t1 - t0
        return t1

    def _extract(self, image: np.ndarray):
        """Feature maps of one image: fmap (C, h, w), cmap (D, h, w), idepth and prior (h, w) or None."""
        t = time.perf_counter()
        x = image_batch(image, self.device)
        extractor = getattr(self.net, "extractor", None)
        with self._autocast():
            if extractor is not None and hasattr(extractor, "encode"):
                enc = extractor.encode(x)
                t = self._tick("backbone", t)
                feats = extractor.decode(enc)
                t = self._tick("heads", t)
            else:
                feats = self.net.extract(x)
                t = self._tick("backbone", t)
        fmap = feats.fmap[0].to(self.feature_dtype)
        cmap = feats.cmap[0].to(self.feature_dtype)
        idepth = None if feats.idepth is None else feats.idepth[0, 0].float()
        prior = None if feats.prior is None else feats.prior[0, 0].float()
        return fmap, cmap, idepth, prior

    def _select(self, fmap, cmap, idepth, prior):
        """Patch centres (M, 2) in map pixels, their features (M, C, P, P), context (M, D), predicted invd."""
        t = time.perf_counter()
        h, w = fmap.shape[-2:]
        r = self.P // 2
        valid = torch.zeros(h, w, dtype=torch.bool)
        valid[r:h - r, r:w - r] = True  # the whole P x P patch lies on the map
        if idepth is not None:
            positive = valid & (idepth.cpu() > 0)  # the paper's [D > 0]
            if positive.any():
                valid = positive
            elif not self.warned_depth:  # e.g. an untrained depth head (ReLU output all zero)
                log.warning("the network predicts no positive inverse depth: patches are selected without "
                            "the [D > 0] mask")
                self.warned_depth = True
        score = prior.cpu() if prior is not None else torch.ones(h, w)
        if self.selector == "adaptive" and not self.warned_cells:
            why = capacity_shortfall(h, w, self.cfg.selector_cell, self.cfg.patches_per_frame)
            if why:
                log.warning(why)
            self.warned_cells = True
        xy = select_patches(score, self.cfg.patches_per_frame, self.cfg.selector_cell, mode=self.selector,
                            stride=1, valid=valid, generator=self.generator)
        xy_t = xy.to(self.device)
        zeros = torch.zeros(xy.shape[0], dtype=torch.long, device=self.device)
        gmap = patch_features(fmap[None], zeros, xy_t, self.P)
        ix, iy = xy_t[:, 0].long(), xy_t[:, 1].long()
        imap = cmap[:, iy, ix].T
        pred = (idepth[iy, ix].cpu().double().numpy() if idepth is not None
                else np.full(xy.shape[0], np.nan))
        self._tick("selector", t)
        return xy.double().numpy(), gmap, imap, pred

    def _new_inverse_depths(self, pred: np.ndarray) -> np.ndarray:
        """Inverse depths of a new keyframe's patches (the paper's depth prior, or DPVO's rule)."""
        g, n = self.graph, pred.shape[0]
        if not self.initialized:
            if self.has_prior:
                return np.full(n, INIT_INV_DEPTH)
            return torch.rand(n, generator=self.generator, dtype=torch.float64).numpy()  # DPVO
        sel = np.isin(g.p_host, g.keyframes[-DPVO_DEPTH_FRAMES:])
        out = np.full(n, float(np.median(g.p_invd[sel])) if sel.any() else INIT_INV_DEPTH)
        if self.cfg.learned.depth_prior and self.has_prior:
            # d * |D_{j-1,j-2}| * median(D_j) / sum(D_{j-1,j-2}), read as: the optimised inverse depths of
            # the last two keyframes' patches (median) over the network's predictions for them (mean) --
            # the factor that brings the prediction to the window's scale. Patches without a positive
            # prediction keep DPVO's value.
            sel = np.isin(g.p_host, g.keyframes[-PRIOR_SCALE_FRAMES:]) & (g.p_pred > 0)
            ok = pred > 0
            if sel.any() and ok.any():
                scale = np.median(g.p_invd[sel]) * sel.sum() / g.p_pred[sel].sum()
                out[ok] = np.clip(pred[ok] * scale, MIN_INV_DEPTH, MAX_INV_DEPTH)
        return out

    # --- the graph ------------------------------------------------------------------------------------
    def _predict_pose(self) -> np.ndarray:
        kf = self.graph.keyframes
        if len(kf) < 2 or self.cfg.learned.motion_model == "static":
            return self.graph.pose_cw[kf[-1]].copy()
        return damped_linear_motion(self.graph.pose_cw[kf[-1]], self.graph.pose_cw[kf[-2]], self.cfg.motion_damping)

    def _add_keyframe(self, fid: int, pose_cw: np.ndarray, rgb: np.ndarray, maps, xy, gmap, imap, pred) -> None:
        g = self.graph
        invd = self._new_inverse_depths(pred)
        g.add_keyframe(fid, pose_cw)
        if fid not in self.store:
            self.store.add(fid, maps)
        full = np.clip(np.round(STRIDE * xy + PIXEL_OFFSET).astype(int), 0, [rgb.shape[1] - 1, rgb.shape[0] - 1])
        colour = rgb[full[:, 1], full[:, 0]] if rgb.ndim == 3 else np.repeat(rgb[full[:, 1], full[:, 0], None], 3, 1)
        ids = g.add_learned_patches(fid, xy, invd, colour, gmap, imap, pred)
        # DPVO's edges: patches of the previous lifetime-1 keyframes into the new frame, and the new
        # patches into the last `patch_lifetime` keyframes (itself included: the operator expects it)
        life = g.keyframes[-self.cfg.patch_lifetime:]
        old = g.p_id[np.isin(g.p_host, life[:-1])]
        g.add_edges(old, fid, g.p_xy[g.rows(old)], np.zeros((old.size, 2)))
        for f in life:
            g.add_edges(ids, f, xy, np.zeros((ids.size, 2)))

    def _edge_index(self):
        """(ii, jj, kk) of every edge as tensors: host position, target position, patch row."""
        g = self.graph
        kf = np.asarray(g.keyframes)
        rows = g.rows(g.e_patch)
        ii = np.searchsorted(kf, g.p_host[rows])
        jj = np.searchsorted(kf, g.e_frame)
        return tuple(torch.as_tensor(a, device=self.device) for a in (ii, jj, rows))

    def _edge_ids(self, host: np.ndarray, target: np.ndarray, patch: np.ndarray):
        """What the update operator groups edges by: frame ids and patch ids (ids grow with time, so a
        patch's edges ordered by target id are ordered by target position)."""
        return tuple(torch.as_tensor(a, device=self.device) for a in (host, target, patch))

    def _reproject(self, poses, xy, invd, ii, jj, kk):
        """(E, P, P, 2) reprojection of every patch pixel into its edge's target; (E,) centre in front."""
        P, r = self.P, self.P // 2
        d = torch.arange(-r, P - r, dtype=xy.dtype, device=xy.device)
        offs = torch.stack(torch.meshgrid(d, d, indexing="ij"), -1).flip(-1)  # [a, b] = (dx = b, dy = a)
        pix = (xy[:, None, None, :] + offs).reshape(-1, 2)
        pts = unproject_patches(pix, invd.repeat_interleave(P * P), self.K_t)
        q = torch.arange(P * P, device=xy.device)
        coords, _, valid = transform_and_project(poses, pts, self.K_t, ii.repeat_interleave(P * P),
                                                 jj.repeat_interleave(P * P), (kk[:, None] * P * P + q).reshape(-1))
        return coords.reshape(-1, P, P, 2), valid.reshape(-1, P, P)[:, r, r]

    def _correlate(self, coords, jj_frames: np.ndarray, kk):
        t = time.perf_counter()
        with self._autocast():
            corr = correlation(self.graph.p_gmap[kk], self.store.levels, coords.float(),
                               self.store.slots(jj_frames, self.device), channels_last=True,
                               zero_slot=ZERO_SLOT)
        self._tick("correlation", t)
        return corr

    def _motion_probe(self, prev: int, fid: int) -> float:
        """Median |flow correction| of the previous keyframe's patches seen in frame `fid`, with no motion."""
        g = self.graph
        ids = g.p_id[g.p_host == prev]
        if ids.size == 0:
            return 0.0
        rows = torch.as_tensor(g.rows(ids), device=self.device)
        xy = torch.as_tensor(g.p_xy, dtype=BA_DTYPE, device=self.device)
        invd = torch.as_tensor(g.p_invd, dtype=BA_DTYPE, device=self.device)
        pose = torch.as_tensor(g.pose_cw[prev], dtype=BA_DTYPE, device=self.device)
        zeros = torch.zeros_like(rows)
        coords, _ = self._reproject(torch.stack([pose, pose]), xy, invd, zeros, zeros + 1, rows)
        corr = self._correlate(coords, np.full(ids.size, fid), rows)
        t = time.perf_counter()
        with self._autocast():
            net = torch.zeros(ids.size, g.e_net.shape[1], device=self.device)
            _, delta, _ = self.net.update(net, g.p_imap[rows], corr, *self._edge_ids(np.full(ids.size, prev),
                                                                                   np.full(ids.size, fid), ids))
        self._tick("update", t)
        return float(delta.float().norm(dim=-1).median())

    def _update(self, first_free: int | None = None) -> None:
        """One iteration over every edge: correlation, update operator, bundle adjustment.

        Keyframes before position `first_free` stay fixed (default: all before the optimisation window,
        and always the first).
        """
        g = self.graph
        kf = g.keyframes
        if len(kf) < 2 or g.e_patch.size == 0:
            return
        ii, jj, kk = self._edge_index()
        self.edges_updated += int(ii.numel())
        dev = self.device
        poses = torch.as_tensor(np.stack([g.pose_cw[f] for f in kf]), dtype=BA_DTYPE, device=dev)
        xy = torch.as_tensor(g.p_xy, dtype=BA_DTYPE, device=dev)
        invd = torch.as_tensor(g.p_invd, dtype=BA_DTYPE, device=dev)
        coords, in_front = self._reproject(poses, xy, invd, ii, jj, kk)
        corr = self._correlate(coords, g.e_frame, kk)

        t = time.perf_counter()
        with self._autocast():
            net, delta, weight = self.net.update(g.e_net, g.p_imap[kk], corr,
                                                 *self._edge_ids(g.p_host[g.rows(g.e_patch)], g.e_frame, g.e_patch))
        g.e_net = net.float()
        c = self.P // 2
        target = torch.nan_to_num(coords[:, c, c] + delta.to(BA_DTYPE))
        # what the backend receives: no weight for a point behind the camera or for an edge into its own host
        keep = (in_front & (ii != jj)).to(BA_DTYPE)[:, None]
        weight = weight.to(BA_DTYPE) * keep
        g.e_xy, g.e_w = target.cpu().numpy(), weight.cpu().numpy()
        t = self._tick("update", t)

        # DPVO: the poses before the optimisation window (and always the first) stay fixed
        t0 = first_free if first_free is not None else max(1, len(kf) - self.cfg.optimization_window)
        fixed = torch.arange(len(kf), device=dev) < t0
        new_poses, new_invd = bundle_adjust(poses, xy, invd, self.K_t, ii, jj, kk, target, weight, fixed,
                                            iterations=self.cfg.ba_iters, damping=self.cfg.ba_damping,
                                            max_residual=self.cfg.max_residual)
        if bool(torch.isfinite(new_poses).all()) and bool(torch.isfinite(new_invd).all()):
            poses_np = new_poses.cpu().numpy()
            for i, f in enumerate(kf):
                g.pose_cw[f] = poses_np[i]
            g.p_invd = new_invd.cpu().numpy()
        else:
            self.refused_steps += 1
        self.updates += 1
        self._tick("ba", t)

    # --- keyframes and freezing ----------------------------------------------------------------------
    def _flow(self, i: int, j: int) -> float:
        """DPVO's motion magnitude (1/4-resolution pixels) of frame i's patches seen from frame j."""
        g = self.graph
        sel = g.p_host == i
        if not sel.any():
            return float("inf")
        T = g.pose_cw[j] @ inv_pose(g.pose_cw[i])
        fx, fy, cx, cy = self.K
        xy, d = g.p_xy[sel], g.p_invd[sel]
        X = np.stack([(xy[:, 0] - cx) / fx, (xy[:, 1] - cy) / fy, np.ones(len(xy))], 1)
        flows = []
        for R in (T[:3, :3], np.eye(3)):  # full motion, then translation only
            Y = X @ R.T + d[:, None] * T[:3, 3]
            ok = Y[:, 2] > 1e-6
            uv = np.stack([fx * Y[ok, 0] / Y[ok, 2] + cx, fy * Y[ok, 1] / Y[ok, 2] + cy], 1)
            flows.append(np.linalg.norm(uv - xy[ok], axis=1).mean() if ok.any() else float("inf"))
        return FLOW_BETA * flows[0] + (1 - FLOW_BETA) * flows[1]

    def _keyframe_removal(self) -> None:
        removed = self._remove_redundant_keyframe(self._flow)
        if removed is not None:
            self.store.drop(removed)

    def _freeze_old(self) -> FactorBatch:
        batch = self._hand_over(self._freeze_old_hosts())
        self.store.keep_only(set(self.graph.keyframes))
        return batch

    def _hand_over(self, batch: FactorBatch) -> FactorBatch:
        self.frozen_edges += batch.num_edges
        return self._full_resolution(batch)

    @staticmethod
    def _full_resolution(batch: FactorBatch) -> FactorBatch:
        """Map pixels -> image pixels (weights stay in [0, 1])."""
        batch.target_xy = STRIDE * batch.target_xy + PIXEL_OFFSET
        batch.new_patch_xy = STRIDE * batch.new_patch_xy + PIXEL_OFFSET
        return batch

    def finish(self) -> FactorBatch:
        g = self.graph
        if not self.initialized:
            return FactorBatch.empty()
        hosts = sorted(set(int(h) for h in g.p_host))
        return self._hand_over(g.freeze_hosts(hosts)) if hosts else FactorBatch.empty()

    def stats(self) -> dict[str, float]:
        g = self.graph
        return {**{f"{k}_s": v for k, v in self.timings.items()}, "keyframes_live": len(g.keyframes),
                "patches_live": int(g.p_id.size), "edges_live": int(g.e_patch.size), "updates": self.updates,
                "edges_per_update_mean": self.edges_updated / max(1, self.updates),
                "frozen_edges": self.frozen_edges, "refused_ba_steps": self.refused_steps, "lost_frames": 0,
                "initialized": self.initialized}
