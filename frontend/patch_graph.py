"""The patch graph and sliding window shared by the frontends (DPVO's idea: factors as plain arrays).

Keyframes hold a world-to-camera pose; patches are hosted by a keyframe (centre pixel, one inverse
depth, colour); an edge (patch, target keyframe) carries a target pixel and a per-axis weight. Edges
stay in the graph (the optimisation sees them) until their patch's host leaves the removal window;
then they are frozen and handed to the backend as a FactorBatch.
"""
from __future__ import annotations

import numpy as np

from dinovo_slam.types import FactorBatch

from .geometry_np import inv_pose


def _append(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.concatenate([a, b.astype(a.dtype)], axis=0)


class PatchGraph:
    def __init__(self) -> None:
        self.keyframes: list[int] = []  # live keyframe ids, oldest first
        self.pose_cw: dict[int, np.ndarray] = {}  # live keyframes
        self.retired_cw: dict[int, np.ndarray] = {}  # keyframes that left the graph (their last estimate)
        self._next_patch = 0
        # patches (rows kept sorted by id, since ids only grow)
        self.p_id = np.zeros(0, np.int64)
        self.p_host = np.zeros(0, np.int64)
        self.p_xy = np.zeros((0, 2))
        self.p_invd = np.zeros(0)
        self.p_rgb = np.zeros((0, 3), np.uint8)
        self.p_last_frame = np.zeros(0, np.int64)  # frame of the latest observation (for tracking)
        self.p_last_xy = np.zeros((0, 2))
        self.p_alive = np.zeros(0, bool)  # still tracked
        # edges
        self.e_patch = np.zeros(0, np.int64)  # patch id
        self.e_frame = np.zeros(0, np.int64)  # target keyframe id
        self.e_xy = np.zeros((0, 2))
        self.e_w = np.zeros((0, 2))

    # --- keyframes -------------------------------------------------------------------------------
    def add_keyframe(self, frame_id: int, pose_cw: np.ndarray) -> None:
        self.keyframes.append(frame_id)
        self.pose_cw[frame_id] = pose_cw.copy()

    def position(self, frame_id: int) -> int:
        return self.keyframes.index(frame_id)

    def remove_keyframe(self, frame_id: int) -> None:
        """Drop a keyframe with its patches and every edge into it (DPVO's keyframe removal)."""
        self.keyframes.remove(frame_id)
        self.pose_cw.pop(frame_id)
        self.delete_patches(self.p_id[self.p_host == frame_id])
        keep = self.e_frame != frame_id
        self._keep_edges(keep)

    # --- patches -----------------------------------------------------------------------------------
    def add_patches(self, host: int, xy: np.ndarray, invd: np.ndarray, rgb: np.ndarray) -> np.ndarray:
        n = xy.shape[0]
        ids = np.arange(self._next_patch, self._next_patch + n, dtype=np.int64)
        self._next_patch += n
        self.p_id = _append(self.p_id, ids)
        self.p_host = _append(self.p_host, np.full(n, host))
        self.p_xy = _append(self.p_xy, xy)
        self.p_invd = _append(self.p_invd, invd)
        self.p_rgb = _append(self.p_rgb, rgb)
        self.p_last_frame = _append(self.p_last_frame, np.full(n, host))
        self.p_last_xy = _append(self.p_last_xy, xy)
        self.p_alive = _append(self.p_alive, np.ones(n, bool))
        return ids

    def rows(self, ids: np.ndarray) -> np.ndarray:
        """Row of each patch id (ids must be live)."""
        return np.searchsorted(self.p_id, ids)

    def delete_patches(self, ids: np.ndarray) -> None:
        if ids.size == 0:
            return
        keep = ~np.isin(self.p_id, ids)
        for name in ("p_id", "p_host", "p_xy", "p_invd", "p_rgb", "p_last_frame", "p_last_xy", "p_alive"):
            setattr(self, name, getattr(self, name)[keep])
        self._keep_edges(~np.isin(self.e_patch, ids))

    # --- edges -------------------------------------------------------------------------------------
    def add_edges(self, patch_ids: np.ndarray, frame_id: int, xy: np.ndarray, weight: np.ndarray) -> None:
        n = patch_ids.shape[0]
        self.e_patch = _append(self.e_patch, patch_ids)
        self.e_frame = _append(self.e_frame, np.full(n, frame_id))
        self.e_xy = _append(self.e_xy, xy)
        self.e_w = _append(self.e_w, np.repeat(np.asarray(weight, float).reshape(-1, 1), 2, axis=1)
                           if np.ndim(weight) == 1 else weight)

    def _keep_edges(self, keep: np.ndarray) -> None:
        self.e_patch, self.e_frame = self.e_patch[keep], self.e_frame[keep]
        self.e_xy, self.e_w = self.e_xy[keep], self.e_w[keep]

    # --- freezing ----------------------------------------------------------------------------------
    def pose_wc(self, frame_id: int) -> np.ndarray:
        """T_wc of a live or retired keyframe."""
        T = self.pose_cw.get(frame_id)
        return inv_pose(self.retired_cw[frame_id] if T is None else T)

    def freeze_hosts(self, hosts: list[int], pose_wc: dict[int, np.ndarray] | None = None) -> FactorBatch:
        """Hand the patches of `hosts` and all their edges over as one FactorBatch and forget them.

        Pose guesses are the graph's own estimates of the frames the batch touches, unless `pose_wc` is given.
        """
        sel = np.isin(self.p_host, hosts)
        ids = self.p_id[sel]
        esel = np.isin(self.e_patch, ids)
        e_patch = self.e_patch[esel]
        host_of_edge = self.p_host[self.rows(e_patch)]
        frames = set(int(f) for f in self.e_frame[esel]) | set(int(h) for h in self.p_host[sel])
        batch = FactorBatch(
            host=host_of_edge.copy(), patch_ids=e_patch.copy(), target_frame=self.e_frame[esel].copy(),
            target_xy=self.e_xy[esel].copy(), weight=self.e_w[esel].copy(),
            new_patch_ids=ids.copy(), new_patch_host=self.p_host[sel].copy(), new_patch_xy=self.p_xy[sel].copy(),
            new_patch_inv_depth=self.p_invd[sel].copy(), new_patch_rgb=self.p_rgb[sel].copy(),
            pose_guesses_wc=({f: pose_wc[f] for f in frames if f in pose_wc} if pose_wc is not None
                             else {f: self.pose_wc(f) for f in frames}),
        )
        self.delete_patches(ids)
        return batch

    def retire_unused(self, keep_last: int) -> None:
        """Move keyframes that host no patch, receive no edge and lie before the last `keep_last` out."""
        used = set(self.p_host.tolist()) | set(self.e_frame.tolist())
        for f in list(self.keyframes[: max(0, len(self.keyframes) - keep_last)]):
            if f not in used:
                self.keyframes.remove(f)
                self.retired_cw[f] = self.pose_cw.pop(f)
