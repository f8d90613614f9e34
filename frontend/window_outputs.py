"""The Frontend protocol's pose outputs for a frontend built on a PatchGraph (keyframe poses, the window,
a pose for every frame through the relative poses of non-keyframes, corrections of the window), and DPVO's
window upkeep both frontends share (keyframe removal, freezing the hosts that left the window), and the
per-frame health sample of the window (dinovo_slam/health.py).

A frontend using this mixin keeps `cfg` (its FrontendConfig), `graph` (a PatchGraph), `order` (every frame
id, in order) and `nonkey` (frame id -> (reference frame, T_frame_cw @ T_ref_wc)) up to date.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dinovo_slam.config import FrontendConfig
from dinovo_slam.health import HealthSample
from dinovo_slam.types import FactorBatch, FlowEstimator, FramePatches, FrontendStatus

from .geometry_np import inv_pose
from .patch_graph import PatchGraph

MAX_CHAIN = 10_000  # longest chain of non-keyframe references followed (guards against a cycle)
HEALTH_PARALLAX_KEYFRAMES = 3  # health parallax and rotation: newest keyframe against the one this many back


class WindowOutputs:
    cfg: FrontendConfig
    graph: PatchGraph
    order: list[int]
    nonkey: dict[int, tuple[int, np.ndarray]]
    K: np.ndarray  # fx, fy, cx, cy of the graph's pixels
    initialized: bool
    restarts: int = 0  # re-initialisations after a tracking loss (a frontend that never re-initialises: 0)
    lost_ids: list[int] | tuple[int, ...] = ()  # frames with too few tracked patches

    def _all_poses_wc(self) -> dict[int, np.ndarray]:
        out = {f: inv_pose(T) for f, T in self.graph.retired_cw.items()}
        out.update({f: inv_pose(T) for f, T in self.graph.pose_cw.items()})
        return out

    def keyframe_poses_wc(self) -> dict[int, np.ndarray]:
        return self._all_poses_wc()

    def status(self) -> FrontendStatus:
        return FrontendStatus(bool(self.initialized), int(self.restarts), tuple(int(f) for f in self.lost_ids))

    def flow_estimator(self) -> FlowEstimator | None:
        return None  # overridden by frontends that can measure flow between arbitrary images

    def frame_patches(self, frame_id: int) -> FramePatches | None:
        """The edges into `frame_id` (image pixel, mean weight); a new keyframe's own patches (weight 1) when
        nothing is tracked into it yet; None for a frame that is no keyframe in the window."""
        g = self.graph
        scale = self.health_pixel_scale  # the graph's pixels -> the image's
        sel = np.asarray(g.e_frame) == frame_id
        if not sel.any():
            hosted = np.asarray(g.p_host) == frame_id
            if not hosted.any():
                return None
            return FramePatches(np.asarray(g.p_xy)[hosted] * scale, np.ones(int(hosted.sum())))
        return FramePatches(np.asarray(g.e_xy)[sel] * scale, np.asarray(g.e_w)[sel].mean(axis=1))

    def window_poses_wc(self) -> dict[int, np.ndarray]:
        return {f: inv_pose(T) for f, T in self.graph.pose_cw.items()}

    def trajectory_wc(self, keyframe_poses_wc: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
        key = self._all_poses_wc()
        if keyframe_poses_wc:
            key.update({f: T for f, T in keyframe_poses_wc.items() if f in key})
        out: dict[int, np.ndarray] = {}
        for f in self.order:
            # follow the references down to a known pose (iteratively: chains of removed keyframes can be
            # longer than Python's recursion limit), then compose back up
            chain = []
            g = f
            while g not in out and g not in key and g in self.nonkey and len(chain) < MAX_CHAIN:
                chain.append(g)
                g = self.nonkey[g][0]
            base = out.get(g, key.get(g, np.eye(4)))
            out.setdefault(g, base)
            for c in reversed(chain):
                base = inv_pose(self.nonkey[c][1] @ inv_pose(base))
                out[c] = base
        return {f: out[f] for f in self.order}

    def apply_correction(self, poses_wc: dict[int, np.ndarray]) -> None:
        """Set live keyframes known to `poses_wc`; move the others rigidly with the newest corrected one."""
        g = self.graph
        common = [f for f in g.keyframes if f in poses_wc]
        if not common:
            return
        correction = poses_wc[common[-1]] @ g.pose_cw[common[-1]]  # T_wc_new @ T_cw_old
        for f in g.keyframes:
            g.pose_cw[f] = inv_pose(poses_wc[f]) if f in poses_wc else inv_pose(correction @ inv_pose(g.pose_cw[f]))

    # --- DPVO's window upkeep ------------------------------------------------------------------------
    def _remove_redundant_keyframe(self, flow: Callable[[int, int], float]) -> int | None:
        """DPVO's keyframe removal: the keyframe `keyframe_index` from the newest goes when the mean flow
        between its two neighbours (`flow(i, j)`, both ways) is below the kind's `keyframe_thresh`; it becomes a
        non-keyframe relative to the older neighbour. Returns the removed frame id."""
        g = self.graph
        kf = g.keyframes
        k = len(kf) - self.cfg.keyframe_index
        if k < 1 or k + 1 >= len(kf):
            return None
        a, b, c = kf[k - 1], kf[k], kf[k + 1]
        if 0.5 * (flow(a, c) + flow(c, a)) >= self.cfg.keyframe_thresh:
            return None
        self.nonkey[b] = (a, g.pose_cw[b] @ inv_pose(g.pose_cw[a]))
        g.remove_keyframe(b)
        return b

    def _freeze_old_hosts(self) -> FactorBatch:
        """Freeze the edges of the patches hosted by keyframes that left the removal window (one batch for
        the backend) and retire the keyframes nothing refers to any more."""
        g = self.graph
        old = g.keyframes[: max(0, len(g.keyframes) - self.cfg.removal_window)]
        hosts = [h for h in old if (g.p_host == h).any()]
        batch = g.freeze_hosts(hosts) if hosts else FactorBatch.empty()
        g.retire_unused(keep_last=self.cfg.removal_window)
        return batch

    # --- health (dinovo_slam/health.py judges the samples) ----------------------------------------------
    health_pixel_scale: float = 1.0  # image pixels per graph pixel (a frontend whose graph lives at a lower
    #                                  resolution sets it, so parallax is reported in image pixels)

    def health_sample(self, min_weight: float,
                      parallax_keyframes: int = HEALTH_PARALLAX_KEYFRAMES) -> HealthSample | None:
        """Health of the newest keyframe, without ground truth (dinovo_slam/health.py says what each number
        means); None before initialisation. Remembers the patch depths for the next sample's depth ratio."""
        g = self.graph
        kf = g.keyframes
        if not getattr(self, "initialized", False) or len(kf) < 2 or g.e_patch.size == 0:
            return None
        new, prev = kf[-1], kf[-2]
        rows = g.rows(g.e_patch)
        hosts = g.p_host[rows]
        cross = hosts != g.e_frame  # an edge into its own host (the learned frontend has them) observes nothing
        w = np.minimum(g.e_w[:, 0], g.e_w[:, 1])  # (faster than .min(axis=1) on an (E, 2) array)
        strong = cross & (w >= min_weight) & (w > 0)  # what the backend inserts
        n_edges = int(cross.sum())
        seen = np.flatnonzero(strong & (g.e_frame == new))
        # the seen patches in the newest camera: host pixel + inverse depth through T_new_host
        T_new = g.pose_cw[new]
        rel = np.stack([T_new @ inv_pose(g.pose_cw[f]) for f in kf])  # (F, 4, 4) host -> newest
        fx, fy, cx, cy = self.K
        r = rows[seen]
        h_idx = np.searchsorted(np.asarray(kf), hosts[seen])  # keyframe ids grow: kf is sorted
        P = np.stack([(g.p_xy[r, 0] - cx) / fx, (g.p_xy[r, 1] - cy) / fy, np.ones(r.size), g.p_invd[r]], axis=1)
        X = np.einsum("nij,nj->ni", rel[h_idx], P)  # homogeneous (x, y, z, invd)
        invd = np.maximum(g.p_invd[r], 1e-12)
        X3 = X[:, :3] / invd[:, None]
        front = X3[:, 2] > 1e-9
        X3 = X3[front]
        median_depth = float(np.median(X3[:, 2])) if X3.shape[0] else float("nan")
        # normalised step: camera-centre step per frame over the scene depth (scale-invariant)
        c_new, c_prev = inv_pose(T_new)[:3, 3], inv_pose(g.pose_cw[prev])[:3, 3]
        step = float(np.linalg.norm(c_new - c_prev)) / max(1, new - prev)
        normalised_step = step / median_depth if median_depth > 0 else float("nan")
        # parallax to the keyframe `parallax_keyframes` back: full relative pose minus its rotation alone
        old = kf[max(0, len(kf) - 1 - parallax_keyframes)]
        T_on = g.pose_cw[old] @ inv_pose(T_new)
        R, t = T_on[:3, :3], T_on[:3, 3]
        Yr = X3 @ R.T
        Y = Yr + t
        ok = (Y[:, 2] > 1e-9) & (Yr[:, 2] > 1e-9)
        if ok.any():
            uv = np.stack([fx * Y[ok, 0] / Y[ok, 2], fy * Y[ok, 1] / Y[ok, 2]], axis=1)
            uv_r = np.stack([fx * Yr[ok, 0] / Yr[ok, 2], fy * Yr[ok, 1] / Yr[ok, 2]], axis=1)
            parallax = float(np.median(np.linalg.norm(uv - uv_r, axis=1))) * self.health_pixel_scale
        else:
            parallax = float("nan")
        rotation = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))
        # depth rescale: the depth of every patch hosted in the optimisation window (the depths that move)
        # against the previous sample; the patches of the then newest keyframe are left out (their depth was
        # a first guess)
        prev_ids, prev_invd = getattr(self, "_health_depths", (np.zeros(0, np.int64), np.zeros(0)))
        rescale = float("nan")
        if prev_ids.size:
            at = np.minimum(np.searchsorted(prev_ids, g.p_id), prev_ids.size - 1)
            shared = prev_ids[at] == g.p_id
            if shared.any():
                rescale = float(np.median(prev_invd[at[shared]] / np.maximum(g.p_invd[shared], 1e-12)))
        keep = np.isin(g.p_host, kf[-self.cfg.optimization_window:-1])
        self._health_depths = (g.p_id[keep].copy(), g.p_invd[keep].copy())
        return HealthSample(keyframe=int(new), tracked=int(seen.size), edges=n_edges,
                            inlier_fraction=float(strong.sum() / n_edges) if n_edges else 0.0,
                            step=step, normalised_step=normalised_step, median_depth=median_depth,
                            depth_rescale=rescale, parallax_px=parallax, rotation_deg=rotation,
                            span_frames=int(new - old))
