"""The Frontend protocol's pose outputs for a frontend built on a PatchGraph (keyframe poses, the window,
a pose for every frame through the relative poses of non-keyframes, corrections of the window).

A frontend using this mixin keeps `graph` (a PatchGraph), `order` (every frame id, in order) and
`nonkey` (frame id -> (reference frame, T_frame_cw @ T_ref_wc)) up to date.
"""
from __future__ import annotations

import numpy as np

from .geometry_np import inv_pose
from .patch_graph import PatchGraph

MAX_CHAIN = 10_000  # longest chain of non-keyframe references followed (guards against a cycle)


class WindowOutputs:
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
