"""The weight-free classical frontend: the patch graph and window of DPVO, with Lucas-Kanade flow.

Each new frame: predict its pose (damped-linear motion), track every live patch from the previous
keyframe with pyramidal LK started at the patch's current reprojection (edge target = LK result, weight
from forward-backward consistency and photometric error), choose new patches with the paper's selector
on an image-structure prior map, run window bundle adjustment, drop a redundant keyframe, and freeze the
patches whose host left the removal window (they go to the backend).
"""
from __future__ import annotations

import logging
import time

import cv2
import numpy as np
import torch

from dinovo_slam.config import FrontendConfig
from dinovo_slam.types import FactorBatch, Frame, Intrinsics

from .ba import bundle_adjust
from .geometry_np import damped_linear_motion, inv_pose, project_patches
from .lk import LKFlowEstimator, LKParams, PyramidCache, global_shift, track_points
from .patch_graph import PatchGraph
from .projective import transform_and_project, unproject_patches
from .selector import select_patches
from .structure import structure_prior
from .window_outputs import WindowOutputs

log = logging.getLogger("dinovo_slam.frontend")

MIN_INIT_TRACKS = 20  # essential-matrix initialisation needs this many tracked patches (and inliers)
MIN_INIT_PARALLAX_PX = 6.0  # median flow between the first and last init keyframe
ESSENTIAL_PX = 1.0  # RANSAC inlier threshold of the essential matrix
HUBER_PX = 2.5  # robust reweighting of window BA residuals
BACKWARD_KEYFRAMES = 0  # new patches get edges to this many previous keyframes (DPVO links both ways);
#   off: chained backward LK carries more outliers and made the synthetic loops less stable (RESULTS.md)
RETRY_BELOW = 0.8  # when fewer than this fraction of tracks succeed, the failures are retried
MAX_GAP_RATIO = 4.0  # the motion model extrapolates at most this many inter-keyframe intervals
MIN_TRACKED = 8  # fewer tracked patches than this and a frame is not used as a keyframe
MAX_SKIPPED_LOST = 2  # after this many such frames in a row, the frontend re-initialises at the current frame
STATIC_REINIT_BASELINE = 0.05  # re-initialising after a loss while the camera stood still: the new map's two-view
#                                baseline is this fraction of the lost map's median depth (no motion to take it from)
# After window BA an observation farther from its reprojection than OUTLIER_SCALE x the median residual
# (at least OUTLIER_MIN_PX) is dropped and its track ends: this removes tracks that slide along occlusion
# boundaries, which stay forward-backward consistent but bias rotation (measured on the synthetic loop).
OUTLIER_SCALE = 3.0
OUTLIER_MIN_PX = 0.5
NEIGHBOUR_DEPTH_K = 3  # a new patch starts at the median inverse depth of this many tracked neighbours,
NEIGHBOUR_DEPTH_RADIUS = 40.0  # if the nearest lies within this many pixels (at 640 px width); else the median
NEIGHBOUR_MAX_INVD = 5.0  # neighbours nearer than 1/this (half the BA's inverse-depth bound) are not used
NEIGHBOUR_DEPTH_SPREAD = 4.0  # and the result stays within this factor of the neighbours' median
PNP_PRESOLVE = True  # the new keyframe's pose from its settled tracked patches (PnP RANSAC) before window BA
PNP_PX = 2.0  # PnP RANSAC inlier threshold (at 640 px width)
PNP_MIN_INLIERS = 20
INIT_PATCH_FACTOR = 3  # keyframes before initialisation get this many times more patches: the two-view
#                        geometry rests on the tracks of the first keyframe alone


class ClassicalFrontend(WindowOutputs):
    def __init__(self, cfg: FrontendConfig, intrinsics: Intrinsics, device: str = "cpu", seed: int = 0) -> None:
        self.cfg = cfg
        self.K = intrinsics.as_array()
        self.K_matrix = intrinsics.matrix()  # 3x3, for OpenCV's geometry
        self.device = torch.device(device)
        self.dtype = torch.float64  # BA in double: the classical graph is small and float32 loses depth precision
        self.graph = PatchGraph()
        self.lk = PyramidCache(LKParams(window=cfg.classical.lk_window, levels=cfg.classical.lk_levels,
                                        fb_sigma=cfg.classical.lk_fb_sigma,
                                        photo_sigma=cfg.classical.lk_photo_sigma))
        self.generator = torch.Generator().manual_seed(seed)
        self.initialized = False
        self.image_size: tuple[int, int] | None = None
        self.nonkey: dict[int, tuple[int, np.ndarray]] = {}  # frame -> (reference frame, T_frame_cw @ T_ref_wc)
        self.order: list[int] = []  # every frame id tracked, in order
        self.position: dict[int, int] = {}  # frame id -> its place in `order`
        self.timings: dict[str, float] = {"lk": 0.0, "select": 0.0, "ba": 0.0, "total": 0.0}
        self.lost_frames = 0
        self.consecutive_lost = 0
        self.restarts = 0  # re-initialisations after a tracking loss
        self.lost_ids: list[int] = []  # frames with too few tracked patches
        # after a loss: (last good keyframe T_cw, the one before, their distance in frames), from which the
        # new segment's poses are extrapolated (constant velocity) and its scale is taken
        self.reinit_motion: tuple[np.ndarray, np.ndarray, int, int] | None = None
        self.reinit_depth = 1.0  # median patch depth of the lost map: the scale when there was no motion
        self.refused_steps = 0
        self.last_tracked = 0

    # ------------------------------------------------------------------------------------------------
    def track(self, frame: Frame) -> FactorBatch:
        t0 = time.perf_counter()
        gray = cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY) if frame.image.ndim == 3 else frame.image
        if self.image_size is None:
            self.image_size = (gray.shape[1], gray.shape[0])
        elif (gray.shape[1], gray.shape[0]) != self.image_size:
            raise ValueError(f"frame {frame.index} ({frame.name}): size {gray.shape[::-1]} differs from the "
                             f"sequence's {self.image_size}")
        fid = frame.index
        self.position[fid] = len(self.order)
        self.order.append(fid)
        self.lk.add(fid, gray)
        if not self.graph.keyframes:
            self._start_keyframe(fid, np.eye(4), frame.image, gray)
            return FactorBatch.empty()
        if not self.initialized:
            self._track_initialising(fid, frame.image, gray)
            batch = FactorBatch.empty()
        else:
            batch = self._track_initialised(fid, frame.image, gray)
        self.timings["total"] += time.perf_counter() - t0
        return batch

    # --- initialisation ------------------------------------------------------------------------------
    def _start_keyframe(self, fid: int, pose_cw: np.ndarray, rgb: np.ndarray, gray: np.ndarray,
                        invd: float = 1.0) -> None:
        self.graph.add_keyframe(fid, pose_cw)
        self._add_patches(fid, rgb, gray, invd)

    def _track_initialising(self, fid: int, rgb: np.ndarray, gray: np.ndarray) -> None:
        prev = self.graph.keyframes[-1]
        g = self.graph
        if int((g.p_alive & (g.p_last_frame == prev)).sum()) < MIN_INIT_TRACKS:
            # nothing left to track from (the initialisation began on a blank or textureless frame, or lost
            # its tracks): begin it again at this frame
            self._restart_initialisation(fid, rgb, gray)
            return
        ids, res = self._track_live(prev, fid, self.graph.pose_cw[prev], use_reprojection=False)
        flow = np.linalg.norm(res.xy[res.ok] - self.graph.p_last_xy[self.graph.rows(ids[res.ok])], axis=1)
        if flow.size == 0 or np.median(flow) < self.cfg.classical.init_min_flow:
            # too little motion: not a keyframe; keep tracking from the previous one
            self.nonkey[fid] = (prev, np.eye(4))
            self.lk.drop(fid)
            return
        self._commit_tracks(ids, res, fid)
        self._start_keyframe(fid, self._init_pose_guess(fid, prev), rgb, gray)
        if len(self.graph.keyframes) >= self.cfg.init_frames:
            self._try_initialise()

    def _restart_initialisation(self, fid: int, rgb: np.ndarray, gray: np.ndarray) -> None:
        g = self.graph
        pose = self._init_pose_guess(fid, g.keyframes[-1])
        for f in list(g.keyframes):  # they become frames posed relative to the new first keyframe
            self.nonkey[f] = (fid, g.pose_cw[f] @ inv_pose(pose))
            g.remove_keyframe(f)
            self.lk.drop(f)
        self._start_keyframe(fid, pose, rgb, gray)

    def _try_initialise(self) -> None:
        g = self.graph
        f0, fl = g.keyframes[0], g.keyframes[-1]
        sel = (g.e_frame == fl) & np.isin(g.e_patch, g.p_id[g.p_host == f0])
        ids = g.e_patch[sel]
        pts0, ptsl = g.p_xy[g.rows(ids)], g.e_xy[sel]
        parallax = np.median(np.linalg.norm(ptsl - pts0, axis=1)) if len(ids) else 0.0
        ok = False
        if len(ids) >= MIN_INIT_TRACKS and parallax >= MIN_INIT_PARALLAX_PX:
            ok = self._initialise_two_view(f0, fl, ids, pts0, ptsl)
        if ok:
            self.initialized = True
            log.info("initialised at frame %d from keyframes %d..%d (%d tracks, parallax %.1f px)",
                     fl, f0, fl, len(ids), parallax)
            return
        # not enough parallax or tracks: slide the init window by demoting its oldest keyframe
        self._demote_oldest()

    def _demote_oldest(self) -> None:
        g = self.graph
        f0 = g.keyframes[0]
        ref = g.keyframes[1]
        g.remove_keyframe(f0)
        self.nonkey[f0] = (ref, np.eye(4))
        self.lk.drop(f0)

    def _initialise_two_view(self, f0: int, fl: int, ids: np.ndarray, pts0: np.ndarray, ptsl: np.ndarray) -> bool:
        g = self.graph
        Kmat = self.K_matrix
        try:
            E, mask = cv2.findEssentialMat(pts0, ptsl, Kmat, method=cv2.RANSAC, prob=0.999,
                                           threshold=ESSENTIAL_PX)
            if E is None or E.shape != (3, 3):
                return False
            n_in, R, t, mask2 = cv2.recoverPose(E, pts0, ptsl, Kmat, mask=mask.copy())
        except cv2.error as exc:  # degenerate tracks (e.g. a solver without real roots): try again later
            log.debug("two-view %d-%d failed: %s", f0, fl, exc)
            return False
        anchor = g.pose_cw[f0]  # identity for the first map; the extrapolated pose after a re-initialisation
        t = t * self._segment_scale(f0, fl)
        log.debug("two-view %d-%d: %d tracks, %d essential inliers, %d in front", f0, fl, len(ids),
                  int(mask.sum()), n_in)
        if n_in < MIN_INIT_TRACKS:
            return False
        T_l = np.eye(4)
        T_l[:3, :3], T_l[:3, 3] = R, t.reshape(3)
        # triangulate the first keyframe's patches
        P0 = Kmat @ np.eye(4)[:3]
        P1 = Kmat @ T_l[:3]
        X = cv2.triangulatePoints(P0, P1, pts0.T, ptsl.T)
        X = (X[:3] / X[3]).T
        good = (mask2.reshape(-1) > 0) & (X[:, 2] > 0)
        z1 = (X @ R.T + t.reshape(1, 3))[:, 2]
        good &= z1 > 0
        if good.sum() < MIN_INIT_TRACKS:
            return False
        rows = g.rows(ids[good])
        g.p_invd[rows] = 1.0 / X[good, 2]
        # intermediate keyframes by PnP on the triangulated patches
        obj = X[good]
        g.pose_cw[fl] = T_l @ anchor
        for f in g.keyframes[1:-1]:
            esel = (g.e_frame == f) & np.isin(g.e_patch, ids[good])
            pose = None
            if esel.sum() >= 6:
                e_rows = np.searchsorted(ids[good], g.e_patch[esel])
                okp, rvec, tvec, _ = cv2.solvePnPRansac(obj[e_rows], g.e_xy[esel], Kmat, None,
                                                       reprojectionError=2.0, iterationsCount=100)
                if okp:
                    pose = np.eye(4)
                    pose[:3, :3], pose[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
            g.pose_cw[f] = (pose if pose is not None else T_l) @ anchor  # BA below refines a fallback
        # other patches: median inverse depth of the triangulated ones
        med = float(np.median(g.p_invd[rows]))
        others = ~np.isin(g.p_id, ids[good]) & (g.p_host != f0)
        g.p_invd[others] = med
        unknown_f0 = (g.p_host == f0) & ~np.isin(g.p_id, ids[good])
        g.p_invd[unknown_f0] = med
        # bundle adjustment: the first two views fix gauge and scale, then everything but the first is free
        self._window_ba(iterations=self.cfg.init_iters, fixed={f0, fl})
        self._window_ba(iterations=self.cfg.init_iters, fixed={f0})
        return True

    # --- steady state --------------------------------------------------------------------------------
    def _track_initialised(self, fid: int, rgb: np.ndarray, gray: np.ndarray) -> FactorBatch:
        g = self.graph
        kf = g.keyframes
        prev = kf[-1]
        if len(kf) >= 2:
            # the last motion, scaled by the frames elapsed (frames skipped after a loss count)
            pos = self.position
            gap = (pos[fid] - pos[kf[-1]]) / max(1, pos[kf[-1]] - pos[kf[-2]])
            guess = damped_linear_motion(g.pose_cw[kf[-1]], g.pose_cw[kf[-2]],
                                         self.cfg.motion_damping * min(gap, MAX_GAP_RATIO))
        else:
            guess = g.pose_cw[prev].copy()
        ids, res = self._track_live(prev, fid, guess, use_reprojection=True, dry_run=True)
        self.last_tracked = int(res.ok.sum())
        if self.last_tracked < MIN_TRACKED:
            self.lost_frames += 1
            self.consecutive_lost += 1
            self.lost_ids.append(fid)
            if self.consecutive_lost <= MAX_SKIPPED_LOST:
                # a blank, blurred or corrupt frame: it gets the motion-model pose, and the next frame is
                # tracked from the last good keyframe again
                log.warning("frame %d: only %d patches tracked; keeping the motion-model pose", fid,
                            self.last_tracked)
                self.nonkey[fid] = (prev, guess @ inv_pose(g.pose_cw[prev]))
                self.lk.drop(fid)
                return FactorBatch.empty()
            # the last good keyframe is too far behind to track from: hand the whole map to the backend and
            # initialise a new one here (a new two-view geometry), continuing the old one's motion and scale
            log.warning("frame %d: tracking lost for %d frames; re-initialising from this frame", fid,
                        self.consecutive_lost)
            return self._reinitialise(fid, rgb, gray)
        self.consecutive_lost = 0
        self._end_lost_tracks(ids, res)
        self._commit_tracks(ids, res, fid)
        invd = self._median_inverse_depth(kf[-3:])
        if PNP_PRESOLVE:
            guess = self._pnp_pose(fid, guess)
        self._start_keyframe(fid, guess, rgb, gray, invd)
        self._track_backward(fid)
        for _ in range(self.cfg.update_iters):
            self._window_ba(iterations=self.cfg.ba_iters)
        self._init_new_depths(fid)
        self._reject_outliers()
        self._keyframe_removal()
        return self._freeze_old()

    # --- re-initialisation after a tracking loss ----------------------------------------------------------
    def _reinitialise(self, fid: int, rgb: np.ndarray, gray: np.ndarray) -> FactorBatch:
        """Freeze the whole map (it goes to the backend), then start a new one at `fid`, whose poses continue
        the last good motion (constant velocity) and whose two-view baseline takes that motion's length."""
        g = self.graph
        kf = g.keyframes
        pos = self.position
        if len(kf) >= 2:
            self.reinit_motion = (g.pose_cw[kf[-1]].copy(), g.pose_cw[kf[-2]].copy(),
                                  pos[kf[-1]], max(1, pos[kf[-1]] - pos[kf[-2]]))
        else:
            self.reinit_motion = (g.pose_cw[kf[-1]].copy(), g.pose_cw[kf[-1]].copy(), pos[kf[-1]], 1)
        invd = self._median_inverse_depth(kf[-3:])
        self.reinit_depth = 1.0 / invd if invd > 0 else 1.0
        hosts = sorted(set(int(h) for h in g.p_host))
        batch = g.freeze_hosts(hosts) if hosts else FactorBatch.empty()
        for f in list(g.keyframes):  # every keyframe leaves the graph with its last estimate
            g.keyframes.remove(f)
            g.retired_cw[f] = g.pose_cw.pop(f)
        self.lk.keep_only({fid})
        self.initialized = False
        self.consecutive_lost = 0
        self.restarts += 1
        self._start_keyframe(fid, self._extrapolated_pose(fid), rgb, gray)
        return batch

    def _extrapolated_pose(self, fid: int) -> np.ndarray:
        """T_cw of frame `fid` by the last good motion before the loss, at constant velocity."""
        assert self.reinit_motion is not None
        last_cw, prev_cw, last_pos, gap = self.reinit_motion
        return damped_linear_motion(last_cw, prev_cw, (self.position[fid] - last_pos) / gap)

    def _init_pose_guess(self, fid: int, prev: int) -> np.ndarray:
        """Pose of a keyframe added while initialising: the previous keyframe's (the first map, where
        the two-view geometry sets them all), or the extrapolated one after a loss."""
        if self.reinit_motion is None:
            return self.graph.pose_cw[prev]
        return self._extrapolated_pose(fid)

    def _segment_scale(self, f0: int, fl: int) -> float:
        """Length of the two-view baseline: 1 for the first map (it sets the scale); after a re-
        initialisation the distance the last good motion predicts, else the lost map's median depth."""
        if self.reinit_motion is None:
            return 1.0
        baseline = float(np.linalg.norm(inv_pose(self._extrapolated_pose(fl))[:3, 3]
                                        - inv_pose(self._extrapolated_pose(f0))[:3, 3]))
        return baseline if baseline > 1e-9 else self.reinit_depth * STATIC_REINIT_BASELINE

    def _init_new_depths(self, fid: int) -> None:
        """Inverse depth of the new keyframe's patches from the tracked patches seen around them in it.

        A street view spans near road and far facades, so the window's median depth (DPVO's rule) is far
        off for most new patches; while the view turns, new patches soon carry the scale, and starting them
        at their neighbours' depth keeps it (measured on the synthetic turns)."""
        g = self.graph
        new = np.flatnonzero(g.p_host == fid)
        seen = np.flatnonzero((g.e_frame == fid) & (g.e_w[:, 0] > 0))
        if new.size == 0 or seen.size < NEIGHBOUR_DEPTH_K:
            return
        rows = g.rows(g.e_patch[seen])
        hosts = g.p_host[rows]
        inv_z = np.zeros(seen.size)
        for h in np.unique(hosts):
            m = hosts == h
            _, z = project_patches(g.pose_cw[int(h)], g.pose_cw[fid], g.p_xy[rows[m]], g.p_invd[rows[m]], self.K)
            inv_z[m] = np.where(z > 0, 1.0 / np.maximum(z, 1e-9), 0.0)
        # neighbours whose depth is settled: hosted two keyframes back or more, and well inside the clamp
        # (a depth BA pushed to the bound would spread to every new patch around it, frame after frame)
        settled = np.isin(hosts, g.keyframes[:-2]) & (g.p_invd[rows] < NEIGHBOUR_MAX_INVD)
        ok = (inv_z > 0) & settled
        if ok.sum() < NEIGHBOUR_DEPTH_K:
            return
        median = float(np.median(inv_z[ok]))
        # brute force: ~100 new patches against ~1000 observations
        d2 = ((g.p_xy[new][:, None, :] - g.e_xy[seen][ok][None, :, :]) ** 2).sum(-1)
        idx = np.argpartition(d2, NEIGHBOUR_DEPTH_K - 1, axis=1)[:, :NEIGHBOUR_DEPTH_K]
        radius = NEIGHBOUR_DEPTH_RADIUS * max(self.image_size or (640, 192)) / 640.0
        near = d2.min(axis=1) <= radius * radius
        local = np.median(inv_z[ok][idx[near]], axis=1)
        g.p_invd[new[near]] = np.clip(local, median / NEIGHBOUR_DEPTH_SPREAD, median * NEIGHBOUR_DEPTH_SPREAD)

    def _pnp_pose(self, fid: int, guess_cw: np.ndarray) -> np.ndarray:
        """T_cw of frame `fid` from the map: PnP RANSAC on its observations of patches hosted two keyframes
        back or more (their depths are settled), started at the motion-model guess (ORB-SLAM tracks the
        local map this way). Window BA alone, started at the motion model, slid the newest pose sideways at
        the onset of turns (translation 90 degrees off with sub-pixel tracks) and the scale followed."""
        g = self.graph
        sel = np.flatnonzero((g.e_frame == fid) & (g.e_w[:, 0] > 0))
        if sel.size < PNP_MIN_INLIERS:
            return guess_cw
        rows = g.rows(g.e_patch[sel])
        hosts = g.p_host[rows]
        settled = np.isin(hosts, g.keyframes[:-1]) & (g.p_invd[rows] > 0)
        if settled.sum() < PNP_MIN_INLIERS:
            return guess_cw
        sel, rows, hosts = sel[settled], rows[settled], hosts[settled]
        X = np.zeros((sel.size, 3))
        fx, fy, cx, cy = self.K
        for h in np.unique(hosts):
            m = hosts == h
            xy, d = g.p_xy[rows[m]], g.p_invd[rows[m]]
            Pc = np.stack([(xy[:, 0] - cx) / fx / d, (xy[:, 1] - cy) / fy / d, 1.0 / d], axis=1)
            T = inv_pose(g.pose_cw[int(h)])
            X[m] = Pc @ T[:3, :3].T + T[:3, 3]
        rvec, _ = cv2.Rodrigues(guess_cw[:3, :3])
        tvec = guess_cw[:3, 3].reshape(3, 1).copy()
        thr = PNP_PX * max(self.image_size or (640, 192)) / 640.0
        try:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(X, g.e_xy[sel], self.K_matrix, None, rvec=rvec.copy(), tvec=tvec,
                                                     useExtrinsicGuess=True, iterationsCount=100,
                                                     reprojectionError=thr, confidence=0.999)
        except cv2.error:
            return guess_cw
        if not ok or inl is None or len(inl) < PNP_MIN_INLIERS:
            return guess_cw
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
        return pose

    def _median_inverse_depth(self, frames: list[int]) -> float:
        g = self.graph
        sel = np.isin(g.p_host, frames)
        return float(np.median(g.p_invd[sel])) if sel.any() else 1.0

    def _track_live(self, prev: int, fid: int, pose_guess_cw: np.ndarray, use_reprojection: bool,
                    dry_run: bool = False):
        """LK from each live patch's latest observation (in `prev`) into frame `fid`.

        Tracks that fail end there, unless `dry_run` (the caller decides after looking at the result).
        """
        t0 = time.perf_counter()
        g = self.graph
        npos = len(g.keyframes)
        age_of = {f: npos - i for i, f in enumerate(g.keyframes)}
        host_pos = np.array([age_of.get(int(h), 10**6) for h in g.p_host], dtype=np.int64)
        live = g.p_alive & (g.p_last_frame == prev)
        if self.initialized:  # before, the first keyframe's tracks must reach the last init keyframe
            live &= host_pos <= self.cfg.patch_lifetime
        ids = g.p_id[live]
        start = g.p_last_xy[live]
        guess = None
        if use_reprojection and ids.size:
            guess = start.copy()
            hosts = g.p_host[live]
            for h in np.unique(hosts):
                m = hosts == h
                uv, z = project_patches(g.pose_cw[int(h)], pose_guess_cw, g.p_xy[live][m], g.p_invd[live][m], self.K)
                okm = (z > 0) & np.isfinite(uv).all(axis=1)
                sub = guess[m]
                sub[okm] = uv[okm]
                guess[m] = sub
        res = track_points(self.lk, prev, fid, start, guess, self.image_size)
        if res.ok.size and res.ok.mean() < RETRY_BELOW:
            # a poor (or no) pose prediction sends LK astray: retry the failures from their previous
            # position moved by the dominant image shift
            retry = np.flatnonzero(~res.ok)
            shift = global_shift(self.lk.get(prev), self.lk.get(fid))
            again = track_points(self.lk, prev, fid, start[retry], start[retry] + shift, self.image_size)
            for name in ("xy", "weight", "ok", "fb_error"):
                getattr(res, name)[retry] = getattr(again, name)
        if not dry_run:
            self._end_lost_tracks(ids, res)
        self.timings["lk"] += time.perf_counter() - t0
        return ids, res

    def _track_backward(self, fid: int) -> None:
        """Edges from the new keyframe's patches to the previous keyframes (DPVO links new patches both
        ways): chained LK back through up to BACKWARD_KEYFRAMES frames, so a new patch's depth is
        constrained at once instead of one frame later."""
        t0 = time.perf_counter()
        g = self.graph
        ids = g.p_id[g.p_host == fid]
        pts = g.p_xy[g.rows(ids)]
        src = fid
        for dst in reversed(g.keyframes[-1 - BACKWARD_KEYFRAMES:-1]):
            if ids.size == 0 or dst not in self.lk:
                break
            shift = global_shift(self.lk.get(src), self.lk.get(dst))
            res = track_points(self.lk, src, dst, pts, pts + shift, self.image_size)
            ok = res.ok
            if ok.any():
                g.add_edges(ids[ok], dst, res.xy[ok], res.weight[ok])
            ids, pts, src = ids[ok], res.xy[ok], dst
        self.timings["lk"] += time.perf_counter() - t0

    def _end_lost_tracks(self, ids: np.ndarray, res) -> None:
        self.graph.p_alive[self.graph.rows(ids[~res.ok])] = False

    def _commit_tracks(self, ids: np.ndarray, res, fid: int) -> None:
        g = self.graph
        ok = res.ok
        if not ok.any():
            return
        g.add_edges(ids[ok], fid, res.xy[ok], res.weight[ok])
        rows = g.rows(ids[ok])
        g.p_last_frame[rows] = fid
        g.p_last_xy[rows] = res.xy[ok]

    def _add_patches(self, fid: int, rgb: np.ndarray, gray: np.ndarray, invd: float) -> None:
        t0 = time.perf_counter()
        border = self.cfg.classical.lk_window // 2 + 2
        prior = torch.from_numpy(structure_prior(gray, stride=4, border=border))
        num = self.cfg.patches_per_frame * (1 if self.initialized else INIT_PATCH_FACTOR)
        xy = select_patches(prior, num, self.cfg.selector_cell, mode=self.cfg.selector,
                            stride=4, valid=prior > 0 if self.cfg.selector != "adaptive" else None,
                            generator=self.generator).numpy().astype(np.float64)
        if xy.shape[0]:
            xi = np.clip(np.round(xy).astype(int), 0, [gray.shape[1] - 1, gray.shape[0] - 1])
            colour = rgb[xi[:, 1], xi[:, 0]] if rgb.ndim == 3 else np.repeat(gray[xi[:, 1], xi[:, 0], None], 3, 1)
            self.graph.add_patches(fid, xy, np.full(len(xy), invd), colour)
        self.timings["select"] += time.perf_counter() - t0

    # --- window bundle adjustment ------------------------------------------------------------------------
    def _window_ba(self, iterations: int, fixed: set[int] | None = None) -> None:
        t0 = time.perf_counter()
        g = self.graph
        kf = g.keyframes
        if len(kf) < 2 or g.e_patch.size == 0:
            return
        if fixed is None:  # steady state: the last `optimization_window` keyframes move, older ones anchor
            free_set = set(kf[-self.cfg.optimization_window:]) - {kf[0]}
        else:
            free_set = set(kf) - fixed
        index = {f: i for i, f in enumerate(kf)}
        rows = g.rows(g.e_patch)
        hosts = g.p_host[rows]
        e_valid = np.array([f in index for f in g.e_frame]) & np.array([h in index for h in hosts])
        involved = e_valid & (np.isin(g.e_frame, list(free_set)) | np.isin(hosts, list(free_set)))
        if not involved.any():
            return
        # every edge of a patch that touches a free keyframe, also those between two fixed keyframes (DPVO
        # keeps them active): they pin the depths of the old patches, through which the fixed part of the
        # window holds the scale of the free part. Without them the old patches' depths were free too, and
        # the scale slid (measured: city seed 101 1.69 -> 0.59 m, KITTI 06 0.040 -> 0.020 m)
        involved = e_valid & np.isin(rows, rows[involved])
        patch_rows, kk = np.unique(rows[involved], return_inverse=True)
        ii = np.array([index[h] for h in hosts[involved]])
        jj = np.array([index[f] for f in g.e_frame[involved]])
        dev, dt = self.device, self.dtype
        poses = torch.as_tensor(np.stack([g.pose_cw[f] for f in kf]), dtype=dt, device=dev)
        xy = torch.as_tensor(g.p_xy[patch_rows], dtype=dt, device=dev)
        invd = torch.as_tensor(g.p_invd[patch_rows], dtype=dt, device=dev)
        target = torch.as_tensor(g.e_xy[involved], dtype=dt, device=dev)
        weight = torch.as_tensor(g.e_w[involved], dtype=dt, device=dev)
        K = torch.as_tensor(self.K, dtype=dt, device=dev)
        fixed_mask = torch.tensor([f not in free_set for f in kf], device=dev)
        ii_t, jj_t, kk_t = (torch.as_tensor(a, device=dev) for a in (ii, jj, kk))
        edges = (xy, K, ii_t, jj_t, kk_t, target)
        with torch.no_grad():
            r, valid = self._residuals(poses, invd, *edges)
            cost = self._robust_cost(r, valid, weight)
            for _ in range(max(1, iterations // 2)):
                # robust reweighting from the current residuals (Huber), then Gauss-Newton steps; a step
                # that raises the robust cost is retried with heavier damping, then refused (a bad pose
                # prediction must not blow the window up)
                w_eff = self._huber_weights(r, valid, weight)
                for damping in (self.cfg.ba_damping, self.cfg.ba_damping * 1e3):
                    new_poses, new_invd = bundle_adjust(poses, xy, invd, K, ii_t, jj_t, kk_t, target, w_eff,
                                                        fixed_mask, iterations=min(2, iterations),
                                                        damping=damping, max_residual=self.cfg.max_residual)
                    new_r, new_valid = self._residuals(new_poses, new_invd, *edges)
                    new_cost = self._robust_cost(new_r, new_valid, weight)
                    if new_cost <= cost:
                        poses, invd, cost, r, valid = new_poses, new_invd, new_cost, new_r, new_valid
                        break
                else:
                    self.refused_steps += 1
                    break
        poses_np = poses.cpu().numpy()
        for f, i in index.items():
            g.pose_cw[f] = poses_np[i]
        g.p_invd[patch_rows] = invd.cpu().numpy()
        self.timings["ba"] += time.perf_counter() - t0

    def _reject_outliers(self) -> None:
        """Zero the weight of observations that disagree with the window's geometry and end their tracks.

        Lucas-Kanade locks onto occlusion boundaries and repeated texture while staying forward-backward
        consistent; the reprojection error after BA is what exposes such tracks.
        """
        g = self.graph
        if g.e_patch.size == 0:
            return
        rows = g.rows(g.e_patch)
        hosts = g.p_host[rows]
        frames = np.array(g.keyframes)
        live = np.isin(g.e_frame, frames) & np.isin(hosts, frames)
        live &= g.e_w[:, 0] > 0
        # the newest pose and the newest patches' depths have had one BA only: judged at the next frame
        live &= (hosts != g.keyframes[-1]) & (g.e_frame != g.keyframes[-1])
        if not live.any():
            return
        index = {f: i for i, f in enumerate(g.keyframes)}
        sel = np.flatnonzero(live)
        dt, dev = self.dtype, self.device
        poses = torch.as_tensor(np.stack([g.pose_cw[f] for f in g.keyframes]), dtype=dt, device=dev)
        K = torch.as_tensor(self.K, dtype=dt, device=dev)
        ii = torch.as_tensor([index[int(h)] for h in hosts[sel]])
        jj = torch.as_tensor([index[int(f)] for f in g.e_frame[sel]])
        r, valid = self._residuals(poses, torch.as_tensor(g.p_invd[rows[sel]], dtype=dt),
                                   torch.as_tensor(g.p_xy[rows[sel]], dtype=dt), K, ii, jj, torch.arange(sel.size),
                                   torch.as_tensor(g.e_xy[sel], dtype=dt))
        err = r.numpy()
        err = np.where(valid.numpy() & np.isfinite(err), err, np.inf)
        # the threshold is relative to the residuals of the same target keyframe: the newest poses are not
        # converged yet (one BA pass each), and a window-wide median, set by the converged old edges,
        # would end most tracks into them in a turn (measured: 393 of 634 edges of one frame at once)
        target = g.e_frame[sel]
        finite = err[np.isfinite(err)]
        floor = max(OUTLIER_MIN_PX, OUTLIER_SCALE * float(np.median(finite))) if finite.size else OUTLIER_MIN_PX
        threshold = np.full(sel.size, floor)
        for f in np.unique(target):
            m = target == f
            finite = err[m][np.isfinite(err[m])]
            if finite.size:
                threshold[m] = max(floor, OUTLIER_SCALE * float(np.median(finite)))
        bad = np.zeros(g.e_patch.size, bool)
        bad[sel] = ~(err < threshold)
        if bad.any():
            g.e_w[bad] = 0.0
            g.p_alive[np.unique(rows[bad])] = False

    @staticmethod
    def _residuals(poses, invd, xy, K, ii, jj, kk, target):
        """Reprojection error (E,) of every edge and whether its point is in front of the target camera."""
        P = unproject_patches(xy, invd, K)
        coords, _, valid = transform_and_project(poses, P, K, ii, jj, kk)[:3]
        return torch.linalg.norm(target - coords, dim=-1), valid

    def _robust_cost(self, r, valid, weight) -> float:
        """Weighted Huber cost of the window; edges that leave the image or the camera's front count fully."""
        r = torch.where(valid & torch.isfinite(r), r.clamp(max=self.cfg.max_residual),
                        torch.full_like(r, self.cfg.max_residual))
        huber = torch.where(r <= HUBER_PX, 0.5 * r * r, HUBER_PX * (r - 0.5 * HUBER_PX))
        return float((weight.mean(dim=-1) * huber).sum())

    @staticmethod
    def _huber_weights(r, valid, weight):
        scale = torch.where(r > HUBER_PX, HUBER_PX / r.clamp(min=1e-9), torch.ones_like(r))
        return weight * scale[:, None] * valid[:, None].to(weight.dtype)

    # --- keyframes and freezing ----------------------------------------------------------------------
    def _motion_magnitude(self, i: int, j: int) -> float:
        g = self.graph
        sel = g.p_host == i
        if not sel.any():
            return float("inf")
        uv, z = project_patches(g.pose_cw[i], g.pose_cw[j], g.p_xy[sel], g.p_invd[sel], self.K)
        ok = z > 0
        return float(np.linalg.norm(uv[ok] - g.p_xy[sel][ok], axis=1).mean()) if ok.any() else float("inf")

    def _keyframe_removal(self) -> None:
        removed = self._remove_redundant_keyframe(self._motion_magnitude)
        if removed is not None:
            self.lk.drop(removed)

    def _freeze_old(self) -> FactorBatch:
        batch = self._freeze_old_hosts()
        # forward tracking needs the newest keyframe, backward edges the few before it
        self.lk.keep_only(set(self.graph.keyframes[-1 - BACKWARD_KEYFRAMES:]))
        return batch

    def finish(self) -> FactorBatch:
        g = self.graph
        if not self.initialized:
            return FactorBatch.empty()
        hosts = sorted(set(int(h) for h in g.p_host))
        return g.freeze_hosts(hosts) if hosts else FactorBatch.empty()

    # --- outputs: keyframe, window and per-frame poses come from WindowOutputs ---------------------------
    def flow_estimator(self) -> LKFlowEstimator:
        """The frontend's flow/weight measurement between two arbitrary images (proximity loop edges)."""
        return LKFlowEstimator(self.lk.params)

    def stats(self) -> dict[str, float]:
        return {**{f"{k}_s": v for k, v in self.timings.items()}, "keyframes_live": len(self.graph.keyframes),
                "patches_live": int(self.graph.p_id.size), "edges_live": int(self.graph.e_patch.size),
                "lost_frames": self.lost_frames, "lost_frame_ids": list(self.lost_ids),
                "restarts": self.restarts, "reinitialisations": self.restarts, "refused_ba_steps": self.refused_steps, "initialized": self.initialized}
