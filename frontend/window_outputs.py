"""The Frontend protocol's pose outputs for a frontend built on a PatchGraph (keyframe poses, the window,
a pose for every frame through the relative poses of non-keyframes, corrections of the window), and DPVO's
window upkeep both frontends share (keyframe removal, freezing the hosts that left the window).

A frontend using this mixin keeps `cfg` (its FrontendConfig), `graph` (a PatchGraph), `order` (every frame
id, in order) and `nonkey` (frame id -> (reference frame, T_frame_cw @ T_ref_wc)) up to date.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dinovo_slam.config import FrontendConfig
from dinovo_slam.types import FactorBatch

from .geometry_np import inv_pose
from .patch_graph import PatchGraph

MAX_CHAIN = 10_000  # longest chain of non-keyframe references followed (guards against a cycle)


class WindowOutputs:
    cfg: FrontendConfig
    graph: PatchGraph
    order: list[int]
    nonkey: dict[int, tuple[int, np.ndarray]]

    def _all_poses_wc(self) -> dict[int, np.ndarray]:
        out = {f: inv_pose(T) for f, T in self.graph.retired_cw.items()}
        out.update({f: inv_pose(T) for f, T in self.graph.pose_cw.items()})
        return out

    def keyframe_poses_wc(self) -> dict[int, np.ndarray]:
        return self._all_poses_wc()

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
        between its two neighbours (`flow(i, j)`, both ways) is below `keyframe_thresh`; it becomes a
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
