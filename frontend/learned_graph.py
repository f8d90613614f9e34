"""The learned frontend's state next to the shared PatchGraph: per-patch features, per-edge hidden states,
and the matching maps of the frames still in the graph.

`LearnedPatchGraph` is the PatchGraph whose patch and edge rows carry torch tensors as well (patch
features, context, the network's predicted inverse depth; the update operator's hidden state per edge),
kept aligned through every deletion the base class does (keyframe removal, freezing, outlier removal).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .patch_graph import PatchGraph


class LearnedPatchGraph(PatchGraph):
    def __init__(self, match_dim: int, context_dim: int, patch_size: int, device: torch.device,
                 feature_dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        P = patch_size
        self.p_gmap = torch.zeros(0, match_dim, P, P, device=device, dtype=feature_dtype)
        self.p_imap = torch.zeros(0, context_dim, device=device, dtype=feature_dtype)
        self.p_pred = np.zeros(0)  # the network's inverse depth at the patch centre (nan: none)
        self.e_net = torch.zeros(0, context_dim, device=device)

    def add_learned_patches(self, host: int, xy: np.ndarray, invd: np.ndarray, rgb: np.ndarray, gmap: Tensor,
                            imap: Tensor, pred: np.ndarray) -> np.ndarray:
        ids = self.add_patches(host, xy, invd, rgb)
        self.p_gmap = torch.cat([self.p_gmap, gmap.to(self.p_gmap.dtype)])
        self.p_imap = torch.cat([self.p_imap, imap.to(self.p_imap.dtype)])
        self.p_pred = np.concatenate([self.p_pred, pred.astype(float)])
        return ids

    def add_edges(self, patch_ids: np.ndarray, frame_id: int, xy: np.ndarray, weight: np.ndarray) -> None:
        super().add_edges(patch_ids, frame_id, xy, weight)
        new = torch.zeros(patch_ids.shape[0], self.e_net.shape[1], device=self.e_net.device, dtype=self.e_net.dtype)
        self.e_net = torch.cat([self.e_net, new])

    def delete_patches(self, ids: np.ndarray) -> None:
        if ids.size == 0:
            return
        keep = ~np.isin(self.p_id, ids)
        keep_t = torch.as_tensor(keep, device=self.p_gmap.device)
        self.p_gmap, self.p_imap, self.p_pred = self.p_gmap[keep_t], self.p_imap[keep_t], self.p_pred[keep]
        super().delete_patches(ids)  # removes their edges through _keep_edges

    def _keep_edges(self, keep: np.ndarray) -> None:
        self.e_net = self.e_net[torch.as_tensor(keep, device=self.e_net.device)]
        super()._keep_edges(keep)


ZERO_SLOT = 0


class FeatureStore:
    """Matching maps (every correlation level) of the frames in the graph, in slots of one tensor per level,
    channels last (slot, h, w, C): the layout the correlation gathers from, kept so it needs no copy.

    Slots are reused when frames leave; the tensors grow (doubling) only if more frames are live at once.
    """

    def __init__(self) -> None:
        self.levels: list[Tensor] = []
        self.slot: dict[int, int] = {}
        self.free: list[int] = []

    def add(self, frame_id: int, maps: list[Tensor]) -> None:
        """`maps`: the frame's map at each level, (C, h_l, w_l)."""
        maps = [m.permute(1, 2, 0) for m in maps]
        if not self.levels:  # slot ZERO_SLOT stays all zeros: what off-map samples read
            self.levels = [m.new_zeros((4, *m.shape)) for m in maps]
            self.free = list(range(ZERO_SLOT + 1, 4))
        if not self.free:
            n = self.levels[0].shape[0]
            self.levels = [torch.cat([t, t.new_zeros(t.shape)]) for t in self.levels]
            self.free = list(range(n, 2 * n))
        s = self.free.pop(0)
        for t, m in zip(self.levels, maps):
            t[s] = m
        self.slot[frame_id] = s

    def drop(self, frame_id: int) -> None:
        s = self.slot.pop(frame_id, None)
        if s is not None:
            self.free.append(s)
            self.free.sort()

    def keep_only(self, frame_ids: set[int]) -> None:
        for f in [f for f in self.slot if f not in frame_ids]:
            self.drop(f)

    def __contains__(self, frame_id: int) -> bool:
        return frame_id in self.slot

    def slots(self, frame_ids: np.ndarray, device: torch.device) -> Tensor:
        """The slot of each of `frame_ids` (all must be stored)."""
        keys = np.array(sorted(self.slot), dtype=np.int64)
        vals = np.array([self.slot[int(k)] for k in keys], dtype=np.int64)
        return torch.as_tensor(vals[np.searchsorted(keys, frame_ids)], device=device)
