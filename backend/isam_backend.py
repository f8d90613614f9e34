"""The GTSAM iSAM2 map: every keyframe pose and every frontend patch, fed the frontend's frozen edges.

Variables: `X(frame id)` Pose3 = T_wc (camera-to-world), `L(patch id)` Point3 in the world.
Factors, per `FactorBatch` (one `ISAM2.update` for the whole batch):
- one `GenericProjectionFactorCal3_S2` per edge with min(weight) >= `cfg.min_weight`, per-axis sigma
  `cfg.pixel_sigma / sqrt(weight)`, wrapped in the robust kernel `cfg.robust` (threshold `cfg.robust_k` in
  sigmas); edges whose target is the patch's own host frame are not inserted (the host observation below
  replaces them);
- per new landmark: its observation in its host frame (host pixel, weight 1, same kernel) and a weak
  `PriorFactorPoint3` at its initial point, sigma = depth x `LANDMARK_PRIOR_PIXELS` x pixel_sigma / f;
- per new frame: a pose prior at the frontend's guess, which is the gauge prior (first frame), the scale
  prior (second frame) or a very weak prior (all others).

Why the priors (monocular BA is singular without them, and iSAM2 then throws IndeterminantLinearSystem):
- Gauge: reprojection errors do not change under a rigid motion of the whole map, so the first frame ever
  inserted gets a tight pose prior at its guess; the map stays in the frontend's world frame, which keeps the
  poses the backend hands back comparable with the frontend window's.
- Scale: they do not change under scaling the whole map either (monocular). The second inserted frame's
  position is held tightly along the first-to-second baseline and loosely across it (rotation loose), so
  exactly the distance between the two guesses - the frontend's scale - is fixed, not the direction of
  travel, which the data determine. A frame that is (numerically) at the first frame's position cannot fix a
  scale; the next frame is used instead.
- A landmark with tiny parallax has an unconstrained depth, and a frame that only a couple of edges reach has
  an unconstrained pose; the weak landmark and pose priors keep every elimination step positive definite while
  pulling far less than the data (centred on the initial values, they bias a landmark by a small fraction of
  its initial depth error in the synthetic tests; `refine` re-centres them on the estimate, which removes that
  bias, and `reseed` on the corrected map). Patches with fewer than `MIN_OBSERVATIONS` distinct usable target frames
  besides the host are not inserted at all: they are kept pending (with their edges) until a later batch
  brings more edges.
- Should an update still throw, the backend rebuilds iSAM2 from the factors it holds, retries the batch
  without the landmark the exception names, and records (and logs) every factor it had to leave out in
  `failures`; nothing is dropped silently.

Relinearisation: iSAM2 relinearises a variable when its step exceeds a threshold. Poses use
`cfg.relinearize_threshold` as it is (rad and map units). For a Point3 landmark the linearisation error
scales with step / depth, so a fixed threshold in map units relinearises far points over and over (each
time re-eliminating their cliques up to the root: the benchmark's 0.1-for-everything run had update spikes
of seconds every `relinearize_skip` batches); landmarks therefore use `cfg.relinearize_threshold` x the
median depth of the first batch's patches (ISAM2 takes one threshold per variable type).

Factor indices: `add`, `add_pose_constraint` return the indices iSAM2's update assigned. They stay valid after
`reseed` (which builds a new iSAM2 whose slots differ): the backend translates them, so `remove_factors`
takes the indices as they were returned.

Long drives (`retire_before`, driven by `backend.active_keyframes`): frames older than the active region
leave iSAM2 with every factor that involves them; their poses are kept, their landmarks frozen in host
coordinates; the oldest frames that stay are anchored at their estimate. Reads (`frame_ids`, `pose_wc`,
`estimate`, `point_w`) and `reseed` cover retired frames and frozen points; a pose constraint to a retired
frame becomes a prior on the other end; batch edges to either are skipped and counted.

Threads: every call runs on the caller's thread, under one lock (the map runs in its own worker process,
dinovo_slam/map_process.py: the gtsam wrapper holds the GIL during `update`, so a worker thread gained
nothing, and that mode was removed).
"""
from __future__ import annotations

import logging
import math
import re
import threading
import time
from array import array
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from dinovo_slam.config import BackendConfig
from dinovo_slam.errors import DinovoError
from dinovo_slam.types import Estimate, FactorBatch, Intrinsics

from . import factors as F
from .rigid_fit import RigidFit, Similarity, fit_similarity

log = logging.getLogger(__name__)

# Patches farther than this many times the batch's median depth are not inserted: a point near infinity (sky,
# far skyline; the frontend clamps such depths at its bound) constrains no translation, and its depth direction
# is so weakly determined that iSAM2's elimination throws IndeterminantLinearSystem on it (measured on the city
# world: whole batches lost, the map's scale off by 2x)
FAR_DEPTH_RATIO = 30.0
MIN_OBSERVATIONS = 2  # distinct target frames (besides the host) a patch needs before it is inserted
MAX_RECOVERY_TRIES = 4  # landmarks left out of one failing batch before the whole batch is set aside
COMPACT_RATIO = 2.0  # a rebuild compacts iSAM2's factor list once it holds this many slots per live factor
MAX_REBUILD_DROPS = 20  # landmarks a rebuild (re-seed, refine) may leave out before it gives up
ROOT_FRAMES = 20  # newest frames kept at the Bayes tree's root by retirements and rebuilds (_root_params)
# A re-seed's Gauss-Newton steps are `backend.reseed_steps` (default 2; each one batch elimination: the last
# builds iSAM2, those before it are plain batch solves, `_rebuild(batch_steps=...)`). The
# re-seeded values move every landmark rigidly with its host, far from the optimum; after one step, iSAM2's
# next relinearisation check (relinearize_skip updates later) re-linearised most of the map in a single batch
# update (4,500-frame tour: the 9th batch after each re-seed took 2.1 s on average, 12 s at most)
ANCHOR_FRAMES = 2  # oldest frames left in iSAM2 after a retirement, held at their estimate (gauge and scale)
_X_CHR, _L_CHR = ord("x"), ord("l")
_SYMBOL_RE = re.compile(r"Symbol:\s*([A-Za-z])(\d+)")


class BackendError(DinovoError):
    """The iSAM2 backend failed in a way it could not recover from, or was used after close()."""


@dataclass
class UpdateRecord:
    """One iSAM2 update: what it was, how long `ISAM2.update` took, graph size after it."""

    kind: str  # "batch" | "constraint" | "remove" | "reseed" | "refine" | "recovery" | "regauge" | "retire"
    seconds: float
    new_factors: int
    factors: int
    landmarks: int
    frames: int


@dataclass
class _Pending:
    """A patch with too few usable observations so far, kept until more edges arrive."""

    host: int
    xy: np.ndarray
    inv_depth: float
    rgb: np.ndarray
    edges: list[tuple[int, np.ndarray, np.ndarray]]  # (target frame, pixel (2,), per-axis sigma (2,))
    guesses: dict[int, np.ndarray]


@dataclass
class _Retirement:
    """A planned retirement (`_plan_retirement`): its op (anchors and constraint priors in, `op.remove`
    out), the retiring frames with their poses, the anchors by frame, and how many landmarks froze."""

    op: "_Op"
    old: list[int]
    poses: dict[int, np.ndarray]
    anchors: dict[int, int]
    frozen: int


@dataclass
class _FrozenTable:
    """The frozen landmarks flattened: row of each patch id (-1: not frozen), host frame and point in the
    host's camera frame per row."""

    row_of: np.ndarray
    hosts: np.ndarray
    p_c: np.ndarray


@dataclass
class _Op:
    """One unit of work for the iSAM2 side, planned (indices assigned) on the caller's thread."""

    kind: str  # "factors" | "remove"
    label: str
    handles: list[int] = field(default_factory=list)
    factors: list = field(default_factory=list)
    values: gtsam.Values | None = None
    frame_priors: dict[int, tuple[int, str]] = field(default_factory=dict)  # fid -> (handle, kind)
    landmarks: dict[int, tuple[int, np.ndarray, int]] = field(default_factory=dict)  # pid -> (host, rgb, prior)
    remove: list[int] = field(default_factory=list)
    keys: list[tuple[int, int]] = field(default_factory=list)  # per factor while planning
    depths: list[float] = field(default_factory=list)  # of the new landmarks in their host frames
    record: str = "batch"  # UpdateRecord.kind of its update


def _grow(a: np.ndarray, n: int, fill: int | bool) -> np.ndarray:
    if n <= a.shape[0]:
        return a
    out = np.full((max(n, 2 * a.shape[0]),) + a.shape[1:], fill, dtype=a.dtype)
    out[: a.shape[0]] = a
    return out


def _symbol(key: int) -> tuple[int, int]:
    s = gtsam.Symbol(int(key))
    return s.chr(), s.index()


def _subset(values: gtsam.Values, keys: set[int]) -> gtsam.Values:
    """The entries of `values` for `keys` (poses X, points L): a copy with the others erased, as a rebuild's
    values usually hold the graph's keys and few more (frames and points leaving it)."""
    out = gtsam.Values(values)
    for k in out.keys():
        if int(k) not in keys:
            out.erase(k)
    return out


def _scaled_translation(T: np.ndarray, k: float) -> np.ndarray:
    out = np.array(T, dtype=np.float64, copy=True)
    out[:3, 3] *= float(k)
    return out


class IsamBackend:
    """Incremental map of keyframe poses and patch landmarks (see the module docstring)."""

    # landmarks relinearise relative to the scene depth (set False before the first add() for one threshold)
    depth_relative_landmark_threshold: bool = True

    def __init__(self, cfg: BackendConfig, intrinsics: Intrinsics) -> None:
        self.cfg = cfg
        self.intrinsics = intrinsics
        self._K = F.calibration(intrinsics)
        self._kernel = F.robust_kernel(cfg.robust, cfg.robust_k)
        prior_px = cfg.landmark_prior_px or F.LANDMARK_PRIOR_PIXELS
        self._lm_rel_sigma = prior_px * cfg.pixel_sigma / (0.5 * (intrinsics.fx + intrinsics.fy))
        host_sigma = cfg.pixel_sigma * cfg.host_sigma_ratio
        self._host_noise = F.pixel_noise(np.array([host_sigma, host_sigma]), self._kernel)

        # Lock order: self._lock (iSAM2 side) may be held while taking self._plan_lock, never the reverse.
        self._lock = threading.RLock()
        self._plan_lock = threading.RLock()

        # ---- planning side (caller's thread; what the graph will hold once queued work is done) ----
        self._p_frames: set[int] = set()
        self._p_landmarks: dict[int, int] = {}  # patch id -> host frame
        self._p_hosted: dict[int, int] = {}  # host frame -> landmarks inserted (backend.max_landmarks_per_frame)
        self._p_pending: dict[int, _Pending] = {}
        self._p_patch_handles: dict[int, array] = {}
        self._p_key_refs: dict[int, int] = {}
        self._p_last_guess: dict[int, np.ndarray] = {}
        self._h_keys = np.zeros((4096, 2), np.int64)  # keys of each factor handle (0 = none)
        self._h_live = np.zeros(4096, bool)
        self._n_handles = 0
        self._gauge_frame: int | None = None
        self._gauge_pose: np.ndarray | None = None
        self._scale_frame: int | None = None
        self._counts = dict(batches=0, edges_received=0, edges_inserted=0, edges_below_min_weight=0,
                            edges_invalid=0, edges_to_host=0, patches_received=0, patches_inserted=0,
                            patches_invalid=0, patches_far=0, pose_constraints=0, factors_removed=0,
                            edges_to_frozen=0, edges_to_retired=0, landmarks_frozen=0, frames_retired=0,
                            corrections_reseeded=0, corrections_regauged=0, patches_capped=0,
                            retirements_in_reseed=0)
        self.correction_fits: list[dict] = []  # per correction with rigid_correction_steps: its RigidFit
        # after a change of world frame (_regauge): the poses the correction gives the frames in iSAM2, which
        # keeps its own values until the loop's constraint has pulled them there (empty after a re-seed)
        self.correction_targets: dict[int, np.ndarray] = {}

        # ---- iSAM2 side (guarded by self._lock) ----
        self._lm_relin: float | None = None  # landmark relinearisation threshold, set by the first landmarks
        self._isam = gtsam.ISAM2(self._params())
        self._h_slot = np.full(4096, -1, np.int64)  # handle -> iSAM2 factor slot (-1: not in iSAM2)
        self._frames: set[int] = set()
        self._landmarks: dict[int, tuple[int, np.ndarray]] = {}  # patch id -> (host, rgb)
        self._frame_prior: dict[int, tuple[int, str]] = {}  # frame id -> (handle, gauge|scale|pose)
        self._lm_prior: dict[int, int] = {}  # patch id -> handle of its weak prior
        self._initial = gtsam.Values()
        self._dead_keys: set[int] = set()
        # retire_before: frames out of iSAM2 with their pose, landmarks frozen in their host camera's
        # coordinates (they move with the host's pose), per host: (patch ids, points (n, 3), colours)
        self._retired: dict[int, np.ndarray] = {}
        self._frozen_host: dict[int, int] = {}  # patch id -> host frame
        self._frozen_table: _FrozenTable | None = None  # _frozen_by_host flattened (points_w); None: stale
        self._frozen_by_host: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._anchors: dict[int, int] = {}  # frame -> handle of the prior that holds it after a retirement
        # the Sim(3) pose graph of the retired map (loop corrections): each retired frame's relative Sim(3) to
        # its successor, measured when it retired, in original units (the structure scales a correction
        # applies are accumulated per frame in _scale), so that a correction never bakes the previous one in
        self._retired_edges: dict[int, tuple[int, np.ndarray]] = {}  # frame a -> (successor b, M_ab)
        self._scale: dict[int, float] = {}  # frame -> product of the re-seeds' structure scales (default 1)
        # pose constraints, for retirement and re-seeds: handle -> (frame i, frame j, T_ij, noise) of a
        # BetweenFactorPose3 between two frames in iSAM2, or handle -> (retired frame r, key frame k, T_rk,
        # noise) of the prior it became on k (re-centred on r's pose whenever a re-seed moves r)
        self._between: dict[int, tuple[int, int, np.ndarray, np.ndarray, bool]] = {}  # ... T_ij, cov, robust
        self._con_priors: dict[int, tuple[int, int, np.ndarray, object]] = {}
        self._replaced: dict[int, int] = {}  # handle of a constraint -> handle of the prior it became
        self._left_with_retired: set[int] = set()  # handles of constraints whose both frames retired
        self.records: list[UpdateRecord] = []
        self.failures: list[dict] = []
        self._num_factors = 0

        self._closed = False

    # ------------------------------------------------------------------ public API: inputs

    def add(self, batch: FactorBatch) -> list[int]:
        """Insert a batch (new frames, landmarks, projection factors) with one iSAM2 update.

        Returns the factor indices of everything inserted. ValueError (nothing changed) if the batch
        references a frame that is neither in the graph nor in `pose_guesses_wc`, or an unknown patch, or is
        malformed. Guesses of frames already in the graph are not used as values (the backend's estimate
        stands), except as the host pose that places a new patch's initial point. Edges to a retired frame
        or a frozen landmark (`retire_before`) are skipped and counted.
        """
        return self._submit(lambda: self._plan_batch(batch))

    def add_pose_constraint(self, frame_i: int, frame_j: int, T_ij: np.ndarray,
                            sigmas: Sequence[float] | np.ndarray, robust: bool = False) -> list[int]:
        """A BetweenFactorPose3 `T_ij = T_wi^-1 T_wj` between two frames in the graph.

        `sigmas`: (rot rad, trans), the six GTSAM-ordered [rx, ry, rz, tx, ty, tz], or a (6, 6) covariance in
        that order. `robust`: wrap the
        noise in the configured robust kernel. Returns the factor indices.
        """
        return self.add_pose_constraints([(frame_i, frame_j, T_ij, sigmas, robust)])

    def add_pose_constraints(self, constraints: Sequence[tuple]) -> list[int]:
        """Several `add_pose_constraint`s (frame_i, frame_j, T_ij, sigmas, robust) in one iSAM2 update: each
        update that links old frames re-eliminates the path between them, so a proximity round pays once."""
        def plan() -> _Op | None:
            op = self._plan_constraints(constraints, "pose constraint")
            return self._finish_plan(op) if op.factors else None
        return self._submit(plan)

    def _plan_constraints(self, constraints: Sequence[tuple], label: str) -> _Op:
        op = _Op("factors", label, values=gtsam.Values(), record="constraint")
        checked = []
        for fi, fj, T_ij, sigmas, robust in constraints:
            fi, fj = int(fi), int(fj)
            for f in (fi, fj):
                if f not in self._p_frames and f not in self._retired:
                    raise ValueError(f"add_pose_constraint: frame {f} is not in the backend's graph")
            if fi in self._retired and fj in self._retired:
                raise ValueError(f"add_pose_constraint({fi}, {fj}): both frames are retired (out of iSAM2)")
            T = F.checked_pose(T_ij, f"add_pose_constraint({fi}, {fj}): T_ij")
            checked.append((fi, fj, T, F.between_covariance(sigmas), bool(robust)))
        for fi, fj, T, cov, robust in checked:  # validated all before planning any
            self._plan_constraint(op, fi, fj, T, cov, robust, self._retired)
        self._counts["pose_constraints"] += len(checked)
        return op

    def _plan_constraint(self, op: _Op, fi: int, fj: int, T: np.ndarray, cov: np.ndarray, robust: bool,
                         fixed: Mapping[int, np.ndarray]) -> int:
        """A pose constraint T_ij: a BetweenFactorPose3, or, when one end is in `fixed` (retired or
        retiring, with its pose), a prior on the other end with the same information."""
        if fj in fixed:  # written from the fixed end: the covariance moved to i's tangent space
            Ad = gtsam.Pose3(T).AdjointMap()
            cov, (fi, fj), T = Ad @ cov @ Ad.T, (fj, fi), np.linalg.inv(T)
        noise = self._constraint_noise(cov, robust)
        if fi in fixed:
            h = self._new_handle(op, gtsam.PriorFactorPose3(X(fj), F.pose3(fixed[fi] @ T), noise), X(fj))
            self._con_priors[h] = (fi, fj, T, noise)
        else:
            h = self._new_handle(op, gtsam.BetweenFactorPose3(X(fi), X(fj), F.pose3(T), noise), X(fi), X(fj))
            self._between[h] = (fi, fj, T, cov, robust)
        return h

    def _constraint_noise(self, cov: np.ndarray, robust: bool):
        noise = gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov + cov.T))
        if robust and self._kernel is not None:
            noise = gtsam.noiseModel.Robust.Create(self._kernel, noise)
        return noise

    def _rescaled_constraints(self, scales: Mapping[int, float]) -> dict[int, object]:
        """Pose constraints after a re-seed: a relative translation is in the units of its first frame's
        structure, which the re-seed scaled (so it is scaled with it), and the priors that constraints to
        retired frames became are re-centred on the retired frames' new poses."""
        out = {}
        for h, (fi, fj, T, cov, robust) in self._between.items():
            k = float(scales.get(fi, 1.0))
            if self._h_live[h] and k != 1.0:
                T = _scaled_translation(T, k)
                self._between[h] = (fi, fj, T, cov, robust)
                out[h] = gtsam.BetweenFactorPose3(X(fi), X(fj), F.pose3(T), self._constraint_noise(cov, robust))
        for h, (r, k_frame, T, noise) in self._con_priors.items():
            if not self._h_live[h]:
                continue
            k = float(scales.get(r, 1.0))
            if k != 1.0:
                T = _scaled_translation(T, k)
                self._con_priors[h] = (r, k_frame, T, noise)
            out[h] = gtsam.PriorFactorPose3(X(k_frame), F.pose3(self._retired[r] @ T), noise)
        return out

    def frame_scales(self, frame_ids: Iterable[int]) -> dict[int, float]:
        """Per frame, the product of the structure scales the re-seeds applied to it (1 if none): the units
        a relative pose measured on the map then is in."""
        with self._lock:
            return {int(f): self._scale.get(int(f), 1.0) for f in frame_ids}

    def pose_graph_edges(self) -> dict[tuple[int, int], np.ndarray]:
        """The retired map's edges for a Sim(3) loop correction: (a, b) -> the relative Sim(3) S_a^-1 S_b in
        the units of the current estimate (each frame's structure at its present scale), from what was
        measured when a retired. A pose graph that uses these for the retired frames, and the current
        estimate only for the active ones, re-solves the old map from its data at every correction."""
        with self._lock:
            out = {}
            for a, (b, M) in self._retired_edges.items():
                if b not in self._retired and b not in self._frames:
                    continue  # the successor left the map: the estimate links a to whatever follows
                ca, cb = self._scale.get(a, 1.0), self._scale.get(b, 1.0)
                E = M.copy()
                E[:3, :3] *= ca / cb
                E[:3, 3] *= ca
                out[(a, b)] = E
            return out

    def remove_factors(self, indices: Iterable[int]) -> None:
        """Remove factors by the indices `add` / `add_pose_constraint` returned (one iSAM2 update).

        A variable left without factors leaves the graph. Removing the gauge or scale prior makes the problem
        singular (BackendError). A pose constraint that a retirement turned into a prior is removed as that
        prior; one that left with its retired frames is already gone (nothing to do).
        """
        def plan() -> _Op | None:
            hs = set()
            for h in {int(i) for i in indices}:
                while h in self._replaced:
                    h = self._replaced[h]
                if h in self._left_with_retired:
                    continue
                hs.add(h)
            hs = sorted(hs)
            bad = [h for h in hs if h < 0 or h >= self._n_handles or not self._h_live[h]]
            if bad:
                raise ValueError(f"remove_factors: no such factor index in the graph: {bad[:10]}"
                                 + (" ..." if len(bad) > 10 else ""))
            if not hs:
                return None
            self._forget(hs)
            self._counts["factors_removed"] += len(hs)
            return _Op("remove", f"remove {len(hs)} factors", remove=hs)
        self._submit(plan)

    def reseed(self, poses_wc: Mapping[int, np.ndarray], scales: Mapping[int, float] | None = None,
               constraints: Sequence[tuple] = (), retire_before: int | None = None) -> list[int]:
        """Replace the estimate after a Sim(3) pose-graph correction and rebuild iSAM2, keeping every factor.

        `constraints`: pose constraints (as `add_pose_constraints` takes them, e.g. the loop that caused the
        correction) inserted with the rebuild instead of in an update after it; returns their indices.
        `retire_before`: frames older than it retire (`retire_before`, planned on the map before the
        correction) in the same rebuild, which then builds only what stays instead of a retirement
        rebuilding the region once more soon after.

        `poses_wc`: corrected T_wc per frame (frames left out keep their estimate). `scales`: per host frame,
        the factor by which the correction scales that frame's landmark depths (default 1). Each landmark is
        moved with its host frame: p_new = T_new_host (s_host * T_old_host^-1 p_old). The soft priors (gauge,
        scale, weak pose and landmark priors) are re-centred on the new values, so they keep the correction.
        """
        self.flush()
        scales = dict(scales or {})
        with self._lock:
            unknown = sorted(int(f) for f in set(poses_wc) | set(scales)
                             if int(f) not in self._frames and int(f) not in self._retired)
            if unknown:
                raise ValueError(f"reseed: frame(s) {unknown[:10]} are not in the backend's graph")
            for f, s in scales.items():
                if not (math.isfinite(float(s)) and float(s) > 0.0):
                    raise ValueError(f"reseed: scale of frame {f} must be a positive number, got {s}")
            new_poses = F.checked_poses(poses_wc, "reseed: pose of frame")
            if not self._frames:
                return []
            if self.cfg.rigid_correction_steps > 0.0:
                fit = self._rigid_fit(new_poses, scales)
                if fit.within(self.cfg.rigid_correction_steps, self.cfg.rigid_correction_deg,
                              self.cfg.rigid_correction_scale):
                    return self._regauge(fit, new_poses, scales, constraints)
            with self._plan_lock:
                folded = self._plan_retirement(int(retire_before)) if retire_before is not None else None
                if folded is not None:  # its factors leave with this rebuild, its anchors come in with it
                    variables = self._variable_keys()  # the planning left iSAM2's variables as they were
                    hs = np.asarray([h for h in folded.op.remove if self._h_slot[h] >= 0], dtype=np.int64)
                    self._h_slot[hs] = -1
                    self._num_factors -= int(hs.size)
                    for f in folded.old:
                        self._retired[f] = folded.poses[f]  # moved to its corrected pose below
                    self._finish_retirement(folded)
                    self._counts["retirements_in_reseed"] += 1
            est = self._isam.calculateEstimate()
            values = gtsam.Values()
            poses: dict[int, np.ndarray] = {}
            for f in self._frames:
                old = est.atPose3(X(f)).matrix()
                poses[f] = new_poses.get(f, old)
                values.insert(X(f), F.pose3(poses[f]))
            self._insert_moved_landmarks(values, est, poses, scales)
            replace = {h: self._frame_prior_factor(f, kind, poses) for f, (h, kind) in self._frame_prior.items()}
            replace.update(self._landmark_priors_at(values, poses))
            replace.update({h: F.gauge_prior(X(f), poses[f]) for f, h in self._anchors.items() if f in poses})
            for f in list(self._retired):
                if f in new_poses:
                    self._retired[f] = new_poses[f]
            for f, s in scales.items():
                self._scale[int(f)] = self._scale.get(int(f), 1.0) * float(s)
            for host, (ids, p_c, rgb) in list(self._frozen_by_host.items()):
                if host in scales:
                    self._frozen_by_host[host] = (ids, p_c * float(scales[host]), rgb)
                    self._frozen_table = None
            replace.update(self._rescaled_constraints(scales))
            # the constraints were measured on the map before this correction: their translations are in
            # frame i's units then, which the correction scaled by scales[i]
            constraints = [(fi, fj, _scaled_translation(T, scales.get(int(fi), 1.0)), sig, robust)
                           for fi, fj, T, sig, robust in constraints]
            with self._plan_lock:  # after the retired poses moved: a constraint to one becomes a prior there
                cop = self._finish_plan(self._plan_constraints(constraints, "re-seed constraints"))
            self._h_slot = _grow(self._h_slot, self._n_handles, -1)
            extra = dict(zip(folded.op.handles, folded.op.factors)) if folded is not None else {}
            extra.update(zip(cop.handles, cop.factors))
            self._rebuild(values, replace, kind="reseed", extra=extra, batch_steps=self.cfg.reseed_steps - 1)
            self.correction_targets = {}
            self._counts["corrections_reseeded"] += 1
            if self.cfg.rigid_correction_steps > 0.0:
                self.correction_fits.append({**fit.as_dict(), "regauged": False})
            self._initial = values
            if folded is not None:
                self._drop_absent(variables)
            with self._plan_lock:
                self._p_last_guess.update(poses)
                if self._gauge_frame in poses:
                    self._gauge_pose = poses[self._gauge_frame]
            return list(cop.handles)

    def _rigid_fit(self, new_poses: Mapping[int, np.ndarray], scales: Mapping[int, float]) -> RigidFit:
        """How far the correction's motion of the frames in iSAM2 is from the similarity that moves the
        region's oldest (anchored) frames (rigid_fit.py)."""
        old = {f: self._isam.calculateEstimatePose3(X(f)).matrix() for f in self._frames}
        fit = fit_similarity(old, new_poses, scales, anchor=sorted(old)[:ANCHOR_FRAMES])
        if fit is None:  # a single frame: the similarity that moves it explains it
            f = next(iter(old))
            T = new_poses.get(f, old[f]) @ np.linalg.inv(old[f])
            k = float(scales.get(f, 1.0))
            fit = RigidFit(Similarity(k, T[:3, :3], new_poses.get(f, old[f])[:3, 3] - k * T[:3, :3] @ old[f][:3, 3]),
                           0.0, 0.0, 1.0)
        return fit

    def _regauge(self, fit: RigidFit, new_poses: Mapping[int, np.ndarray], scales: Mapping[int, float],
                 constraints: Sequence[tuple]) -> list[int]:
        """A correction that moves iSAM2's region as one similarity G (`fit`), applied as a change of world
        frame by G^-1: the region keeps its values (no re-seed, nothing re-eliminated but what the new
        factors touch), every retired frame takes G^-1 of its corrected pose and its structure the scale
        left after G's, and the priors that constraints to retired frames became are re-centred. The
        region's deformation that G does not explain (within rigid_correction_steps / _deg) is left to the
        loop's constraint, which goes in with the re-centred priors in one iSAM2 update. Holds both locks."""
        inv = fit.similarity.inverse()
        s = fit.similarity.s
        left = {r: float(scales.get(r, 1.0)) / s for r in self._retired}  # structure scale in the new frame
        for r in list(self._retired):
            self._retired[r] = inv.pose(new_poses.get(r, self._retired[r]))
            if left[r] != 1.0:
                self._scale[r] = self._scale.get(r, 1.0) * left[r]
        for host, (ids, p_c, rgb) in list(self._frozen_by_host.items()):
            if host in left and left[host] != 1.0:
                self._frozen_by_host[host] = (ids, p_c * left[host], rgb)
                self._frozen_table = None
        # ... and the region's frames keep their structure: their scale bookkeeping stays as it is
        replace = self._rescaled_constraints(left)
        # without the robust kernel: the loop's constraint is what pulls the region over the deformation the
        # change of frame left (a few keyframe steps, tens of sigmas), where a Huber kernel pulls as L1
        constraints = [(fi, fj, _scaled_translation(T, left.get(int(fi), 1.0)), sig, False)
                       for fi, fj, T, sig, _ in constraints]
        with self._plan_lock:
            op = self._plan_constraints(constraints, "rigid correction")
            op.record = "regauge"
            n_loop = len(op.factors)
            old = sorted(h for h in replace if self._h_live[h] and self._h_slot[h] >= 0)
            swapped: dict[int, tuple[int, tuple]] = {}
            for h in old:
                factor = replace[h]
                keys = [int(k) for k in factor.keys()]
                h2 = self._new_handle(op, factor, keys[0], keys[1] if len(keys) > 1 else 0)
                swapped[h] = (h2, self._between.get(h) or self._con_priors[h])
            self._finish_plan(op)
            self._forget(old)  # after the new handles took their references: no variable leaves
            for h, (h2, entry) in swapped.items():
                (self._between if len(entry) == 5 else self._con_priors)[h2] = entry
                self._replaced[h] = h2
            op.remove = old
            self._h_slot = _grow(self._h_slot, self._n_handles, -1)
        self._retire_by_removal(op, np.asarray(old, dtype=np.int64))
        # where the correction puts the region's frames in the new world frame: iSAM2 is pulled there by the
        # loop's constraint over the next updates, and the frontend's window goes there at once (left where
        # it was, its next keyframes come in at the uncorrected poses)
        self.correction_targets = {f: inv.pose(new_poses[f]) for f in self._frames if f in new_poses}
        self._counts["corrections_regauged"] += 1
        self.correction_fits.append({**fit.as_dict(), "regauged": True, "recentred": len(old)})
        log.info("loop correction as a change of world frame (scale %.4f; region off one similarity by %.2f "
                 "steps, %.2f deg); %d priors re-centred", s, fit.steps, fit.deg, len(old))
        return list(op.handles[:n_loop])

    def _insert_moved_landmarks(self, values: gtsam.Values, est: gtsam.Values, poses: Mapping[int, np.ndarray],
                                scales: Mapping[int, float]) -> None:
        """Each landmark of `est` into `values`, moved with its host: p_new = T_new (s T_old^-1 p_old), in one
        array operation (a loop per landmark took 0.5 s of a re-seed at 13,000 landmarks)."""
        if not self._landmarks:
            return
        pids = np.sort(np.fromiter(self._landmarks, dtype=np.int64, count=len(self._landmarks)))
        hosts = np.fromiter((self._landmarks[p][0] for p in pids.tolist()), dtype=np.int64, count=pids.size)
        P = self._points_of(est, pids)
        moving = np.isin(hosts, np.fromiter(poses, dtype=np.int64, count=len(poses)))
        for host in np.unique(hosts[moving]).tolist():
            m = hosts == host
            T_old, T_new = est.atPose3(X(host)).matrix(), poses[host]
            p_c = (P[m] - T_old[:3, 3]) @ T_old[:3, :3] * float(scales.get(host, 1.0))
            P[m] = p_c @ T_new[:3, :3].T + T_new[:3, 3]
        for pid, p in zip(pids.tolist(), P):
            values.insert(L(pid), gtsam.Point3(p))

    @staticmethod
    def _points_of(values: gtsam.Values, pids: np.ndarray) -> np.ndarray:
        """The points of landmarks `pids` (sorted) in `values`: one C++ call when `values` holds exactly
        those landmarks (iSAM2's estimate: its only Point3s, in key order, and L(p) orders as p), else one
        lookup each (KeyError-like failure for a missing one, as before)."""
        keys = np.asarray(values.keys(), dtype=np.uint64)
        lm = keys[(keys >> np.uint64(56)) == np.uint64(_L_CHR)] & np.uint64((1 << 56) - 1)
        if np.array_equal(lm.astype(np.int64), pids):
            return np.asarray(gtsam.utilities.extractPoint3(values), dtype=np.float64).reshape(-1, 3)
        return np.array([values.atPoint3(L(int(p))) for p in pids], dtype=np.float64).reshape(-1, 3)

    def refine(self, iterations: int = 2) -> None:
        """Gauss-Newton iterations over the whole graph: rebuild iSAM2 linearised at the current estimate.

        Incremental updates only relinearise variables whose step exceeds `relinearize_threshold`, so the
        estimate carries linearisation error of that order; call this before exporting a final map. Each
        iteration also re-centres the weak pose and landmark priors on the current estimate: they then act
        as damping only, and the fixed point is the data's own optimum (gauge and scale priors stay). Each
        iteration costs one batch elimination of the whole graph.
        """
        self.flush()
        with self._lock:
            for _ in range(max(0, int(iterations))):
                if not self._frames:
                    return
                est = self._isam.calculateEstimate()
                poses = {f: est.atPose3(X(f)).matrix() for f in self._frames}
                replace = {h: F.weak_pose_prior(X(f), poses[f]) for f, (h, kind) in self._frame_prior.items()
                           if kind == "pose"}
                replace.update(self._landmark_priors_at(est, poses))
                self._rebuild(est, replace, kind="refine")

    def retire_before(self, boundary: int) -> int:
        """Frames older than `boundary` leave iSAM2: the map's optimisation stays the size of the active region.

        Bounded cost on long drives (DPVO's sliding window, ORB-SLAM's local map): every factor that involves
        such a frame is removed in one iSAM2 update; their landmarks, and landmarks left with fewer than two
        observations, are frozen in their host camera's coordinates. A retired frame keeps its pose
        (`pose_wc`, `frame_ids`), frozen points keep following their host (`estimate`, `point_w`), and a
        Sim(3) correction (`reseed`) still moves and rescales both: loop closure bends the whole map through
        the loop module's pose graph, while iSAM2 refines only the active region. The ANCHOR_FRAMES oldest
        frames that stay are held at their estimate by tight priors (the retired map fixed the gauge and the
        scale). Returns the number of frames retired.
        """
        with self._lock, self._plan_lock:
            plan = self._plan_retirement(int(boundary))
            if plan is None:
                return 0
            self._apply_retire(plan.op, plan.old, plan.poses)
            self._finish_retirement(plan)
            return len(plan.old)

    def _plan_retirement(self, b: int) -> "_Retirement | None":
        """The bookkeeping of `retire_before(b)` (landmarks frozen, constraints to retiring frames turned
        into priors, anchors planned, the factors to remove listed) without touching iSAM2; None if nothing
        retires. Holds both locks."""
        old = sorted(f for f in self._frames if f < b)
        stay = sorted(f for f in self._frames if f >= b)
        if not old or len(stay) < ANCHOR_FRAMES:
            return None
        n = self._n_handles
        live = np.nonzero(self._h_live[:n])[0]
        keys = self._h_keys[live]
        old_keys = np.array([X(f) for f in old], dtype=np.uint64).view(np.int64)
        touches_old = np.isin(keys, old_keys).any(axis=1)
        # landmarks: hosted by a retiring frame, or left with fewer than two observations
        lost = keys[touches_old].ravel()
        lost = lost[(lost >> 56) == _L_CHR] & ((1 << 56) - 1)
        pids_lost, counts = np.unique(lost, return_counts=True)
        freeze = [pid for pid, host in self._p_landmarks.items() if host < b]
        hosted_old = set(freeze)
        for pid, k in zip(pids_lost.tolist(), counts.tolist()):
            if pid in hosted_old or pid not in self._p_landmarks:
                continue
            hs = np.frombuffer(self._p_patch_handles.get(pid, array("q")), dtype=np.int64)
            if int(self._h_live[hs].sum()) - 1 - k < 2:  # minus its prior and the removed observations
                freeze.append(pid)
        remove = set(live[touches_old].tolist())
        for pid in freeze:
            hs = np.frombuffer(self._p_patch_handles.get(pid, array("q")), dtype=np.int64)
            remove.update(hs[self._h_live[hs]].tolist())
        poses = {f: self._isam.calculateEstimatePose3(X(f)).matrix() for f in {*old, *stay[:ANCHOR_FRAMES]}}
        by_host: dict[int, list[int]] = {}
        for pid in freeze:
            by_host.setdefault(self._p_landmarks[pid], []).append(pid)
        for host, pids in by_host.items():
            T = poses[host] if host in poses else self._isam.calculateEstimatePose3(X(host)).matrix()
            P = np.array([self._isam.calculateEstimatePoint3(L(p)) for p in pids]).reshape(-1, 3)
            self._add_frozen(host, np.asarray(pids, np.int64), (P - T[:3, 3]) @ T[:3, :3],
                             np.array([self._landmarks[p][1] for p in pids], np.uint8).reshape(-1, 3))
        op = _Op("factors", f"retire {len(old)} frames before {b}", values=gtsam.Values(), record="retire")
        anchors = {f: self._new_handle(op, F.gauge_prior(X(f), poses[f]), X(f)) for f in stay[:ANCHOR_FRAMES]
                   if f not in self._anchors}
        # a pose constraint between a retiring frame and one that stays becomes a prior on the latter
        retiring = {f: poses[f] for f in old}
        kept = [(h, self._between[h]) for h in sorted(remove) if h in self._between]
        for h, (fi, fj, T, cov, robust) in kept:
            if (fi in retiring) != (fj in retiring):
                self._replaced[h] = self._plan_constraint(op, fi, fj, T, cov, robust, retiring)
            else:
                self._left_with_retired.add(h)
        self._left_with_retired.update(h for h in remove if h in self._con_priors)  # its frame retires
        self._record_retired_edges(old, stay[0], poses)
        self._finish_plan(op)
        self._forget(sorted(remove))
        for pid in freeze:
            self._p_landmarks.pop(pid, None)
            self._p_patch_handles.pop(pid, None)
        for pid in [p for p, d in self._p_pending.items() if d.host < b]:
            del self._p_pending[pid]  # they would be inserted with a retired host
        op.remove = sorted(remove)
        self._h_slot = _grow(self._h_slot, self._n_handles, -1)
        return _Retirement(op, old, poses, anchors, len(freeze))

    def _finish_retirement(self, plan: "_Retirement") -> None:
        self._anchors.update(plan.anchors)
        for f in plan.old:
            self._anchors.pop(f, None)
            self._p_frames.discard(f)
        self._counts["landmarks_frozen"] += plan.frozen
        self._counts["frames_retired"] += len(plan.old)
        self._counts["factors_removed"] += len(plan.op.remove)

    def _record_retired_edges(self, old: list[int], first_staying: int, poses: Mapping[int, np.ndarray]) -> None:
        """Each retiring frame's relative Sim(3) to its successor, in original units (see _retired_edges)."""
        chain = [*old, first_staying]
        for a, b in zip(chain[:-1], chain[1:]):
            ca, cb = self._scale.get(a, 1.0), self._scale.get(b, 1.0)
            M = np.linalg.inv(poses[a]) @ poses[b]
            M[:3, :3] *= cb / ca
            M[:3, 3] /= ca
            self._retired_edges[a] = (b, M)

    def _add_frozen(self, host: int, ids: np.ndarray, p_c: np.ndarray, rgb: np.ndarray) -> None:
        if host in self._frozen_by_host:
            i0, p0, c0 = self._frozen_by_host[host]
            ids, p_c, rgb = np.concatenate([i0, ids]), np.concatenate([p0, p_c]), np.concatenate([c0, rgb])
        self._frozen_by_host[host] = (ids, p_c, rgb)
        self._frozen_table = None
        for p in ids.tolist():
            self._frozen_host[p] = host

    def _frozen_lookup(self) -> _FrozenTable:
        """Every frozen landmark in flat arrays, indexed by patch id (built again after a retirement or a
        re-seed changed them): `points_w` then places thousands of frozen points without a loop per point."""
        if self._frozen_table is None:
            parts = list(self._frozen_by_host.items())
            ids = np.concatenate([i for _, (i, _, _) in parts]) if parts else np.zeros(0, np.int64)
            hosts = np.concatenate([np.full(len(i), h, np.int64) for h, (i, _, _) in parts]) if parts else ids
            p_c = np.concatenate([q for _, (_, q, _) in parts]) if parts else np.zeros((0, 3))
            row_of = np.full(int(ids.max()) + 1 if ids.size else 0, -1, dtype=np.int64)
            row_of[ids] = np.arange(ids.size)
            self._frozen_table = _FrozenTable(row_of, hosts, p_c)
        return self._frozen_table

    def is_frozen(self, patch_ids: Iterable[int]) -> np.ndarray:
        """Per patch: whether `retire_before` took it out of the optimisation (its point is still readable)."""
        with self._lock:
            return np.array([int(p) in self._frozen_host for p in patch_ids], dtype=bool)

    def is_retired(self, frame_id: int) -> bool:
        with self._lock:
            return int(frame_id) in self._retired

    def _apply_retire(self, op: _Op, old: list[int], poses: Mapping[int, np.ndarray]) -> None:
        """The anchors in, every factor of the retiring frames and frozen landmarks out: by a rebuild
        (`backend.retire_by_rebuild`), else in one iSAM2 update (a rebuild if that update fails)."""
        hs = np.asarray([h for h in op.remove if self._h_slot[h] >= 0], dtype=np.int64)
        if self.cfg.retire_by_rebuild:
            # iSAM2 afresh from the factors that stay, at the current estimate: one batch elimination of
            # the active region, whatever was removed
            self._rebuild_without(op, hs, self._isam.calculateEstimate(), kind="retire")
        else:
            self._retire_by_removal(op, hs)
        for f in old:
            self._retired[f] = poses[f]
            if f in self._frames:  # pragma: no cover - every factor of a retired frame was removed
                log.warning("retire: frame %d still has factors in iSAM2", f)

    def _retire_by_removal(self, op: _Op, hs: np.ndarray) -> None:
        slots = [int(s) for s in self._h_slot[hs]]
        graph = gtsam.NonlinearFactorGraph()
        for f in op.factors:
            graph.push_back(f)
        t0 = time.perf_counter()
        params = self._root_params()  # iSAM2 would put the removed factors' variables at the root
        params.removeFactorIndices = slots
        try:
            result = self._isam.update(graph, gtsam.Values(), params)
        except Exception as exc:  # gtsam raises RuntimeError subclasses: rebuild without the removed factors
            log.warning("%s: iSAM2 update failed (%s); rebuilding", op.label, " ".join(str(exc).split())[:200])
            self._rebuild_without(op, hs, self._isam.getLinearizationPoint(), kind="recovery")
            return
        self._h_slot[hs] = -1
        if op.handles:
            self._h_slot[np.asarray(op.handles, dtype=np.int64)] = list(result.getNewFactorsIndices())
        self._num_factors += len(op.handles) - int(hs.size)
        self._drop_variables(list(result.getUnusedKeys()))
        self._record(op.record, time.perf_counter() - t0, len(op.handles))

    def _rebuild_without(self, op: _Op, hs: np.ndarray, values: gtsam.Values, kind: str) -> None:
        """A rebuild with the factors `hs` out and `op`'s planned factors in; the variables it leaves without
        a factor leave the graph."""
        before = self._variable_keys()
        self._h_slot[hs] = -1
        self._num_factors -= int(hs.size)
        self._rebuild(values, {}, kind=kind, extra=dict(zip(op.handles, op.factors)))
        self._drop_absent(before)

    def _variable_keys(self) -> set[int]:
        return {X(f) for f in self._frames} | {L(p) for p in self._landmarks}

    def _drop_absent(self, before: Iterable[int]) -> None:
        """The variables of `before` that the last rebuild left without a factor leave the graph."""
        exists = self._isam.valueExists  # not getLinearizationPoint: a copy of every value
        self._drop_variables([k for k in before if not exists(k)])

    def _drop_variables(self, keys: Iterable[int]) -> None:
        """iSAM2 side: these variables left the graph (their last factor was removed)."""
        for k in keys:
            c, idx = _symbol(k)
            if c == _X_CHR:
                self._frames.discard(idx)
                self._frame_prior.pop(idx, None)
            else:
                self._landmarks.pop(idx, None)
                self._lm_prior.pop(idx, None)
            if self._initial.exists(k):
                self._initial.erase(k)

    def _frozen_points(self, poses: Mapping[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ids, world points and colours of the frozen landmarks, placed by their hosts' poses in `poses`."""
        ids, pts, rgb = [np.zeros(0, np.int64)], [np.zeros((0, 3))], [np.zeros((0, 3), np.uint8)]
        for host, (i, p_c, c) in self._frozen_by_host.items():
            T = poses.get(host)
            if T is not None:
                ids.append(i)
                pts.append(p_c @ T[:3, :3].T + T[:3, 3])
                rgb.append(c)
        return np.concatenate(ids), np.concatenate(pts), np.concatenate(rgb)

    def _landmark_priors_at(self, values: gtsam.Values, poses: Mapping[int, np.ndarray]) -> dict[int, object]:
        """Every landmark's weak prior re-centred on `values` (depth measured from its host in `poses`)."""
        out = {}
        for pid, h in self._lm_prior.items():
            host = self._landmarks[pid][0]
            if host not in poses:
                continue  # its host frame left the graph: the prior stays as it was
            p = values.atPoint3(L(pid))
            T = poses[host]
            d = float(((p - T[:3, 3]) @ T[:3, :3])[2])
            if d > 0.0:
                out[h] = F.landmark_prior(L(pid), p, d, self._lm_rel_sigma)
        return out

    def flush(self) -> None:
        """Every call is applied when it returns: nothing to wait for (kept for callers that read after
        writing, so that the contract does not depend on how the backend schedules its updates)."""

    def close(self) -> None:
        """Further add() calls raise BackendError."""
        self._closed = True

    def __enter__(self) -> "IsamBackend":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ public API: outputs

    def has_frame(self, frame_id: int) -> bool:
        """Whether the map has the frame: in iSAM2 or retired (`retire_before`)."""
        with self._lock:
            return int(frame_id) in self._frames or int(frame_id) in self._retired

    def frame_ids(self) -> list[int]:
        """Every keyframe of the map, retired ones included."""
        with self._lock:
            return sorted([*self._frames, *self._retired])

    def landmark_ids(self) -> list[int]:
        """Every landmark of the map: optimised and frozen (`retire_before`)."""
        with self._lock:
            return sorted([*self._landmarks, *self._frozen_host])

    def pose_wc(self, frame_id: int) -> np.ndarray:
        """Current best T_wc (4x4) of a frame in the map; KeyError if it is not (yet) there."""
        with self._lock:
            f = int(frame_id)
            if f in self._retired:
                return self._retired[f].copy()
            if f not in self._frames:
                raise KeyError(f"frame {f} is not in the backend's graph")
            return self._isam.calculateEstimatePose3(X(f)).matrix()

    def poses_wc(self, frame_ids: Iterable[int]) -> dict[int, np.ndarray]:
        with self._lock:
            return {int(f): self.pose_wc(f) for f in frame_ids}

    def point_w(self, patch_id: int) -> np.ndarray:
        with self._lock:
            p = int(patch_id)
            if p in self._frozen_host:
                host = self._frozen_host[p]
                ids, p_c, _ = self._frozen_by_host[host]
                T = self.pose_wc(host)
                return T[:3, :3] @ p_c[int(np.flatnonzero(ids == p)[0])] + T[:3, 3]
            if p not in self._landmarks:
                raise KeyError(f"patch {p} is not in the backend's graph")
            return np.asarray(self._isam.calculateEstimatePoint3(L(p)), dtype=np.float64)

    def points_w(self, patch_ids: Iterable[int]) -> np.ndarray:
        """`point_w` of many patches at once, (n, 3); NaN rows for patches not in the map (pending, left
        out). Frozen points are placed by their hosts' poses in one product (the loop detectors read tens of
        thousands a round: a loop per point took 18 s of the 4,500-frame tour's proximity rounds)."""
        with self._lock:
            ids = np.asarray(list(patch_ids) if not isinstance(patch_ids, np.ndarray) else patch_ids,
                             dtype=np.int64).ravel()
            out = np.full((ids.size, 3), np.nan)
            tab = self._frozen_lookup()
            rows = np.full(ids.size, -1, dtype=np.int64)
            known = (ids >= 0) & (ids < tab.row_of.size)
            rows[known] = tab.row_of[ids[known]]
            frozen = rows >= 0
            if frozen.any():
                r = rows[frozen]
                hosts, which = np.unique(tab.hosts[r], return_inverse=True)
                T = np.stack([self.pose_wc(int(h)) for h in hosts.tolist()])[which.ravel()]
                out[frozen] = np.einsum("nij,nj->ni", T[:, :3, :3], tab.p_c[r]) + T[:, :3, 3]
            for k in np.flatnonzero(~frozen).tolist():
                p = int(ids[k])
                if p in self._landmarks:
                    out[k] = self._isam.calculateEstimatePoint3(L(p))
            return out

    def inv_depths(self, patch_ids: Iterable[int]) -> dict[int, float]:
        """Current inverse depth of each patch in its host frame (for feeding back into the frontend)."""
        with self._lock:
            out = {}
            for p in patch_ids:
                host = self._frozen_host[int(p)] if int(p) in self._frozen_host else self._landmarks[int(p)][0]
                T = self.pose_wc(host)
                z = float(((self.point_w(p) - T[:3, 3]) @ T[:3, :3])[2])
                out[int(p)] = 1.0 / z if z != 0.0 else math.inf
            return out

    def estimate(self) -> Estimate:
        """All poses and landmark points (ids, colours) of the graph, from one full solve of the Bayes tree."""
        with self._lock:
            if not self._frames and not self._retired:
                return Estimate({}, np.zeros((0, 3)), np.zeros((0,), np.int64), np.zeros((0, 3), np.uint8))
            vals = self._isam.calculateEstimate()
            poses = {f: vals.atPose3(X(f)).matrix() for f in self._frames}
            poses.update({f: T.copy() for f, T in self._retired.items()})
            poses = dict(sorted(poses.items()))
            ids = np.array(sorted(self._landmarks), dtype=np.int64)
            pts = gtsam.utilities.extractPoint3(vals).reshape(-1, 3)  # in key order = patch-id order
            if pts.shape[0] != ids.shape[0]:  # pragma: no cover - guards the key-order assumption
                pts = np.array([vals.atPoint3(L(int(p))) for p in ids]).reshape(-1, 3)
            rgb = np.array([self._landmarks[int(p)][1] for p in ids], dtype=np.uint8).reshape(-1, 3)
            if self._frozen_by_host:
                f_ids, f_pts, f_rgb = self._frozen_points(poses)
                ids, pts, rgb = np.concatenate([ids, f_ids]), np.concatenate([pts, f_pts]), np.concatenate([rgb, f_rgb])
                order = np.argsort(ids, kind="stable")
                ids, pts, rgb = ids[order], pts[order], rgb[order]
            return Estimate(poses, pts, ids, rgb)

    def patch_factors(self, patch_id: int) -> list[int]:
        """Indices of the factors that involve a patch's landmark (host observation, prior, edges)."""
        with self._plan_lock:
            return list(self._p_patch_handles.get(int(patch_id), ()))

    def factor_graph(self) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """A copy of every factor in the graph and the initial values the variables were inserted with."""
        self.flush()
        with self._lock:
            graph = gtsam.NonlinearFactorGraph()
            held = self._isam.getFactorsUnsafe()
            for slot in range(held.size()):
                if held.exists(slot):
                    graph.push_back(held.at(slot))
            initial = gtsam.Values()
            initial.insert(self._initial)
            return graph, initial

    @property
    def update_times(self) -> list[float]:
        """Wall time (s) of each batch's ISAM2.update."""
        with self._lock:
            return [r.seconds for r in self.records if r.kind == "batch"]

    def sizes(self) -> dict[str, int]:
        """The graph's size now (cheap: for a per-batch record)."""
        with self._lock:
            return dict(frames=len(self._frames), landmarks=len(self._landmarks),
                        frozen_landmarks=len(self._frozen_host), retired_frames=len(self._retired),
                        factors=self._num_factors)

    def stats(self) -> dict:
        with self._lock, self._plan_lock:
            t = np.array([r.seconds for r in self.records if r.kind == "batch"])
            out = dict(self._counts)
            out.update(
                frames=len(self._frames), landmarks=len(self._landmarks), factors=self._num_factors,
                frozen_landmarks=len(self._frozen_host), retired_frames=len(self._retired),
                patches_pending=len(self._p_pending), updates=len(self.records), batch_updates=int(t.size),
                update_ms_mean=float(t.mean() * 1e3) if t.size else 0.0,
                update_ms_median=float(np.median(t) * 1e3) if t.size else 0.0,
                update_ms_max=float(t.max() * 1e3) if t.size else 0.0,
                update_s_total=float(t.sum()),
                landmark_relinearize_threshold=self._lm_relin,
                failures=len(self.failures),
                factors_rejected=sum(len(f["handles"]) for f in self.failures),
                correction_fits=[dict(c) for c in self.correction_fits],
            )
            return out

    # ------------------------------------------------------------------ submission

    def _submit(self, plan) -> list[int]:
        if self._closed:
            raise BackendError("the backend is closed")
        with self._lock, self._plan_lock:
            op = plan()
            if op is not None:
                self._apply(op)
        return list(op.handles) if op is not None else []

    # ------------------------------------------------------------------ planning (caller's thread)

    def _new_handle(self, op: _Op, factor, key_a: int, key_b: int = 0) -> int:
        """Queue a factor in `op`; its index is fixed now, the tables are filled by `_finish_plan`."""
        h = self._n_handles + len(op.factors)
        op.factors.append(factor)
        op.keys.append((key_a, key_b))
        return h

    def _finish_plan(self, op: _Op) -> _Op:
        n0, n = self._n_handles, len(op.factors)
        if n:
            self._h_keys = _grow(self._h_keys, n0 + n, 0)
            self._h_live = _grow(self._h_live, n0 + n, False)
            self._h_keys[n0:n0 + n] = np.array(op.keys, dtype=np.uint64).view(np.int64).reshape(n, 2)
            self._h_live[n0:n0 + n] = True
            refs = self._p_key_refs
            for a, b in op.keys:
                refs[a] = refs.get(a, 0) + 1
                if b:
                    refs[b] = refs.get(b, 0) + 1
        op.handles = list(range(n0, n0 + n))
        op.keys = []
        self._n_handles = n0 + n
        return op

    def _forget(self, handles: Iterable[int]) -> None:
        """Planning side: these factors are gone; variables left without factors leave the graph."""
        by_patch: dict[int, set[int]] = {}
        for h in handles:
            if not self._h_live[h]:
                continue
            self._h_live[h] = False
            self._between.pop(h, None)
            self._con_priors.pop(h, None)
            for k in self._h_keys[h]:
                k = int(k)
                if not k:
                    continue
                c, idx = _symbol(k)
                if c == _L_CHR:
                    by_patch.setdefault(idx, set()).add(h)
                n = self._p_key_refs.get(k, 0) - 1
                if n > 0:
                    self._p_key_refs[k] = n
                    continue
                self._p_key_refs.pop(k, None)
                if c == _X_CHR:
                    self._p_frames.discard(idx)
                else:
                    self._p_landmarks.pop(idx, None)
        for pid, hs in by_patch.items():
            if pid not in self._p_landmarks:
                self._p_patch_handles.pop(pid, None)
            elif pid in self._p_patch_handles:
                self._p_patch_handles[pid] = array("q", (h for h in self._p_patch_handles[pid] if h not in hs))

    def _plan_batch(self, batch: FactorBatch) -> _Op | None:
        cfg = self.cfg
        host = np.asarray(batch.host, dtype=np.int64).reshape(-1)
        pids = np.asarray(batch.patch_ids, dtype=np.int64).reshape(-1)
        tgt = np.asarray(batch.target_frame, dtype=np.int64).reshape(-1)
        xy = np.asarray(batch.target_xy, dtype=np.float64).reshape(-1, 2)
        w = np.asarray(batch.weight, dtype=np.float64).reshape(-1, 2)
        E = host.shape[0]
        if not (pids.shape[0] == tgt.shape[0] == xy.shape[0] == w.shape[0] == E):
            raise ValueError(f"FactorBatch: edge arrays differ in length (host {E}, patch_ids {pids.shape[0]}, "
                             f"target_frame {tgt.shape[0]}, target_xy {xy.shape[0]}, weight {w.shape[0]})")
        npid = np.asarray(batch.new_patch_ids, dtype=np.int64).reshape(-1)
        nhost = np.asarray(batch.new_patch_host, dtype=np.int64).reshape(-1)
        nxy = np.asarray(batch.new_patch_xy, dtype=np.float64).reshape(-1, 2)
        ninv = np.asarray(batch.new_patch_inv_depth, dtype=np.float64).reshape(-1)
        nrgb = np.asarray(batch.new_patch_rgb).reshape(-1, 3)
        P = npid.shape[0]
        if not (nhost.shape[0] == nxy.shape[0] == ninv.shape[0] == nrgb.shape[0] == P):
            raise ValueError("FactorBatch: new_patch_* arrays differ in length")
        guesses = {int(f): T for f, T in (batch.pose_guesses_wc or {}).items()}

        # ---- validate everything before changing any state ----
        new_desc: dict[int, _Pending] = {}
        rgb8 = np.clip(nrgb, 0, 255).astype(np.uint8)
        inv = np.where(np.isfinite(nxy).all(1), ninv, np.nan).tolist()  # a bad pixel makes the patch invalid
        for k, pid in enumerate(npid.tolist()):
            if pid in new_desc or pid in self._p_landmarks or pid in self._p_pending:
                raise ValueError(f"FactorBatch: patch {pid} is described as new but is already known")
            new_desc[pid] = _Pending(int(nhost[k]), nxy[k].copy(), inv[k], rgb8[k], [], {})
        referenced = set(host.tolist()) | set(tgt.tolist()) | set(nhost.tolist())
        missing = sorted(f for f in referenced if f not in self._p_frames and f not in guesses
                         and f not in self._retired)
        if missing:
            raise ValueError(f"FactorBatch: frame(s) {missing[:10]} are not in the backend's graph and have no "
                             f"pose guess in pose_guesses_wc")
        checked = {f: F.checked_pose(guesses[f], f"FactorBatch.pose_guesses_wc[{f}]")
                   for f in referenced if f in guesses}
        finite = np.isfinite(xy).all(1) & np.isfinite(w).all(1)
        wmin = np.where(finite, w.min(1), -1.0)
        to_host = finite & (tgt == host)
        strong = finite & (wmin >= cfg.min_weight) & (wmin > 0.0)
        keep = strong & ~to_host
        gone = [f for f in referenced if f in self._retired]  # a retired frame takes no new factors
        if gone:
            retired = np.isin(host, gone) | np.isin(tgt, gone)
            self._counts["edges_to_retired"] += int((keep & retired).sum())
            keep &= ~retired
        sig = cfg.pixel_sigma / np.sqrt(np.where(keep[:, None], w, 1.0))  # per-axis sigma of each edge
        pids_l, host_l, tgt_l, keep_l = pids.tolist(), host.tolist(), tgt.tolist(), keep.tolist()
        by_patch: dict[int, list[int]] = {}
        owner_of: dict[int, int] = {}
        for e in range(E):
            pid = pids_l[e]
            owner = owner_of.get(pid)
            if owner is None:
                if pid in new_desc:
                    owner = new_desc[pid].host
                elif pid in self._p_landmarks:
                    owner = self._p_landmarks[pid]
                elif pid in self._p_pending:
                    owner = self._p_pending[pid].host
                elif pid in self._frozen_host:
                    owner = self._frozen_host[pid]
                else:
                    raise ValueError(f"FactorBatch: edge {e} observes patch {pid}, which is neither new in this "
                                     f"batch nor in the backend")
                owner_of[pid] = owner
            if host_l[e] != owner:
                raise ValueError(f"FactorBatch: edge {e} says patch {pid} is hosted by frame {host_l[e]}, "
                                 f"but it is hosted by frame {owner}")
            if pid in self._frozen_host:
                self._counts["edges_to_frozen"] += 1
            elif keep_l[e]:
                by_patch.setdefault(pid, []).append(e)

        c = self._counts
        c["batches"] += 1
        c["edges_received"] += E
        c["edges_invalid"] += int((~finite).sum())
        c["edges_to_host"] += int(to_host.sum())
        c["edges_below_min_weight"] += int((finite & ~to_host & ~strong).sum())
        c["patches_received"] += P
        self._p_last_guess.update(checked)

        # ---- which patches go in now ----
        insert: list[tuple[int, _Pending]] = []
        candidates = list(new_desc.items()) + [(p, self._p_pending[p]) for p in by_patch if p in self._p_pending]
        inv_depths = [d.inv_depth for _, d in candidates if math.isfinite(d.inv_depth) and d.inv_depth > 0.0]
        min_inv_depth = float(np.median(inv_depths)) / FAR_DEPTH_RATIO if inv_depths else 0.0
        for pid, desc in candidates:
            if desc.host in self._retired:
                self._p_pending.pop(pid, None)
                continue
            if not (math.isfinite(desc.inv_depth) and desc.inv_depth > 0.0):
                c["patches_invalid"] += 1
                log.debug("patch %d: invalid inverse depth %r or pixel; not inserted", pid, desc.inv_depth)
                self._p_pending.pop(pid, None)
                continue
            if desc.inv_depth < min_inv_depth:
                c["patches_far"] += 1
                self._p_pending.pop(pid, None)
                continue
            for e in by_patch.get(pid, ()):
                desc.edges.append((tgt_l[e], xy[e], sig[e]))
            targets = {t for t, _, _ in desc.edges}
            if len(targets) >= MIN_OBSERVATIONS:
                insert.append((pid, desc))
                self._p_pending.pop(pid, None)
            else:
                for f in targets | {desc.host}:
                    if f in checked:
                        desc.guesses[f] = checked[f]
                self._p_pending[pid] = desc
        if cfg.max_landmarks_per_frame is not None and insert:
            insert = self._cap_per_host(insert)
        old_edges = [(pid, e) for pid, es in by_patch.items() if pid in self._p_landmarks for e in es]
        if not insert and not old_edges:
            return None

        # ---- new frames (sorted by id: the first ever is the gauge frame, then the scale frame) ----
        needed: dict[int, np.ndarray | None] = {}
        for pid, desc in insert:
            for f in {desc.host, *(t for t, _, _ in desc.edges)}:
                if f not in self._p_frames:
                    needed[f] = checked.get(f, desc.guesses.get(f))
        for pid, e in old_edges:
            f = tgt_l[e]
            if f not in self._p_frames:
                needed[f] = checked.get(f)
        op = _Op("factors", f"batch {c['batches']}", values=gtsam.Values())
        for f in sorted(needed):
            T = needed[f]
            if T is None:  # pragma: no cover - guesses were checked above or stored with the pending patch
                raise ValueError(f"FactorBatch: no pose guess for frame {f}")
            op.values.insert(X(f), F.pose3(T))
            if self._gauge_frame is None:
                kind = "gauge"
                self._gauge_frame, self._gauge_pose = f, T
            elif self._scale_frame is None and self._gauge_pose is not None and \
                    F.baseline(self._gauge_pose, T) >= F.MIN_SCALE_BASELINE:
                kind = "scale"
                self._scale_frame = f
            else:
                kind = "pose"
            h = self._new_handle(op, self._frame_prior_factor(f, kind, {f: T, self._gauge_frame: self._gauge_pose}),
                                 X(f))
            op.frame_priors[f] = (h, kind)
            self._p_frames.add(f)
            self._p_last_guess.setdefault(f, T)

        # ---- landmarks and their factors ----
        K, kernel, Factor, Sigmas = self._K, self._kernel, gtsam.GenericProjectionFactorCal3_S2, \
            gtsam.noiseModel.Diagonal.Sigmas
        Robust = gtsam.noiseModel.Robust.Create
        intr = self.intrinsics
        for pid, desc in insert:
            T_host = checked.get(desc.host)
            if T_host is None:
                T_host = desc.guesses.get(desc.host, self._p_last_guess.get(desc.host))
            depth = 1.0 / desc.inv_depth
            p_c = np.array([(desc.xy[0] - intr.cx) / intr.fx * depth, (desc.xy[1] - intr.cy) / intr.fy * depth, depth])
            p_w = T_host[:3, :3] @ p_c + T_host[:3, 3]
            lk = L(pid)
            op.values.insert(lk, p_w)
            first = self._n_handles + len(op.factors)
            prior_h = self._new_handle(op, F.landmark_prior(lk, p_w, depth, self._lm_rel_sigma), lk)
            xk = X(desc.host)
            self._new_handle(op, Factor(desc.xy, self._host_noise, xk, lk, K), xk, lk)
            for t, uv, s_e in desc.edges:
                noise = Sigmas(s_e) if kernel is None else Robust(kernel, Sigmas(s_e))
                tk = X(t)
                op.factors.append(Factor(uv, noise, tk, lk, K))
                op.keys.append((tk, lk))
            self._p_patch_handles[pid] = array("q", range(first, self._n_handles + len(op.factors)))
            self._p_landmarks[pid] = desc.host
            op.landmarks[pid] = (desc.host, desc.rgb, prior_h)
            op.depths.append(depth)
            c["patches_inserted"] += 1
            c["edges_inserted"] += len(desc.edges)
        for pid, e in old_edges:  # observations of landmarks already in the graph (e.g. loop edges)
            noise = Sigmas(sig[e]) if kernel is None else Robust(kernel, Sigmas(sig[e]))
            tk, lk = X(tgt_l[e]), L(pid)
            h = self._new_handle(op, Factor(xy[e], noise, tk, lk, K), tk, lk)
            self._p_patch_handles.setdefault(pid, array("q")).append(h)
            c["edges_inserted"] += 1
        return self._finish_plan(op)

    def _cap_per_host(self, insert: list[tuple[int, "_Pending"]]) -> list[tuple[int, "_Pending"]]:
        """At most `backend.max_landmarks_per_frame` landmarks per host frame: the best-observed patches (most
        distinct target frames, then the largest summed information 1/sigma^2 of their edges; patch id breaks
        ties, so the choice is deterministic). The rest are left out of the map for good. Every iSAM2 update,
        re-seed and retirement costs about in proportion to the landmarks in the active region."""
        def score(item: tuple[int, _Pending]) -> tuple[int, float, int]:
            pid, desc = item
            sig = np.array([s for _, _, s in desc.edges], dtype=np.float64).reshape(len(desc.edges), -1)
            info = float(np.mean(1.0 / np.square(sig), axis=1).sum())  # one array operation per patch
            return (-len({t for t, _, _ in desc.edges}), -info, pid)

        cap = int(self.cfg.max_landmarks_per_frame)
        by_host: dict[int, list[tuple[int, _Pending]]] = {}
        for item in insert:
            by_host.setdefault(item[1].host, []).append(item)
        kept: list[tuple[int, _Pending]] = []
        for host, items in by_host.items():
            room = max(cap - self._p_hosted.get(host, 0), 0)
            if len(items) > room:
                items = sorted(items, key=score)
                self._counts["patches_capped"] += len(items) - room
                items = items[:room]
            self._p_hosted[host] = self._p_hosted.get(host, 0) + len(items)
            kept.extend(items)
        keep = {pid for pid, _ in kept}
        return [item for item in insert if item[0] in keep]  # insertion order as before

    def _frame_prior_factor(self, f: int, kind: str, poses: Mapping[int, np.ndarray]):
        T = poses[f]
        if kind == "gauge":
            return F.gauge_prior(X(f), T)
        if kind == "scale":
            anchor = poses.get(self._gauge_frame) if self._gauge_frame is not None else None
            if anchor is not None and F.baseline(anchor, T) >= F.MIN_SCALE_BASELINE:
                return F.scale_prior(X(f), anchor, T)
        return F.weak_pose_prior(X(f), T)

    # ------------------------------------------------------------------ iSAM2 side (holds self._lock)

    def _params(self) -> gtsam.ISAM2Params:
        p = gtsam.ISAM2Params()
        thr = self.cfg.relinearize_threshold
        if self._lm_relin is None:
            p.setRelinearizeThreshold(thr)
        else:  # poses: as configured; landmarks: relative to the scene's depth (module docstring)
            per_type = gtsam.ISAM2ThresholdMap()
            per_type.insert(("x", np.full(6, thr)))
            per_type.insert(("l", np.full(3, self._lm_relin)))
            p.setRelinearizeThreshold(per_type)
        p.relinearizeSkip = self.cfg.relinearize_skip
        p.setFactorization("CHOLESKY")
        p.findUnusedFactorSlots = False  # indices grow monotonically: an index never names two factors
        return p

    def _record(self, kind: str, seconds: float, new_factors: int) -> None:
        self.records.append(UpdateRecord(kind, seconds, new_factors, self._num_factors, len(self._landmarks),
                                         len(self._frames)))

    def _apply(self, op: _Op) -> None:
        self._h_slot = _grow(self._h_slot, self._n_handles, -1)
        if op.kind == "remove":
            self._apply_remove(op)
        else:
            self._apply_factors(op)

    def _apply_factors(self, op: _Op) -> None:
        if self._lm_relin is None and op.depths and self._num_factors == 0 and \
                self.depth_relative_landmark_threshold:
            self._lm_relin = self.cfg.relinearize_threshold * float(np.median(op.depths))
            self._isam = gtsam.ISAM2(self._params())
        handles, factors = op.handles, op.factors
        if self._dead_keys:  # factors planned on variables an earlier failed update had to leave out
            keep = [i for i, f in enumerate(factors)
                    if all(k not in self._dead_keys or op.values.exists(k) for k in f.keys())]
            if len(keep) < len(factors):
                kept = set(keep)
                dropped = [handles[i] for i in range(len(factors)) if i not in kept]
                self._reject(op.label, dropped, "observes a variable an earlier failed update left out")
                handles, factors = [handles[i] for i in keep], [factors[i] for i in keep]
        values = op.values
        for attempt in range(MAX_RECOVERY_TRIES + 1):
            if not factors:
                return
            if attempt:
                values = _subset(values, {k for f in factors for k in f.keys() if values.exists(k)})
            graph = gtsam.NonlinearFactorGraph()
            for f in factors:
                graph.push_back(f)
            t0 = time.perf_counter()
            try:
                result = self._isam.update(graph, values)
            except Exception as exc:  # gtsam raises RuntimeError subclasses; be broad, then recover
                handles, factors = self._recover(op, handles, factors, values, exc, attempt)
                continue
            self._commit(op, handles, factors, values, result, time.perf_counter() - t0)
            return

    def _commit(self, op: _Op, handles: list[int], factors: list, values: gtsam.Values,
                result: gtsam.ISAM2Result, seconds: float) -> None:
        slots = list(result.getNewFactorsIndices())
        if len(slots) != len(handles):  # pragma: no cover - iSAM2 assigns one slot per new factor
            raise BackendError(f"{op.label}: iSAM2 assigned {len(slots)} slots to {len(handles)} factors")
        self._h_slot[np.asarray(handles, dtype=np.int64)] = slots
        self._num_factors += len(handles)
        live = set(handles)
        for f, (h, kind) in op.frame_priors.items():
            if h in live:
                self._frames.add(f)
                self._frame_prior[f] = (h, kind)
        for pid, (host, rgb, prior_h) in op.landmarks.items():
            if prior_h in live:
                self._landmarks[pid] = (host, rgb)
                self._lm_prior[pid] = prior_h
        if self._dead_keys:
            self._dead_keys.difference_update(values.keys())
        self._initial.insert(values)
        self._record(op.record, seconds, len(handles))

    def _recover(self, op: _Op, handles: list[int], factors: list, values: gtsam.Values, exc: Exception,
                 attempt: int) -> tuple[list[int], list]:
        """An update threw: restore iSAM2 from the factors it held, leave out the offending landmark."""
        msg = " ".join(str(exc).split())
        log.warning("%s: iSAM2 update failed (%s); rebuilding and retrying", op.label, msg[:200])
        self._rebuild(self._isam.getLinearizationPoint(), {}, kind="recovery")
        m = _SYMBOL_RE.search(str(exc))
        key = None
        if m and m.group(1) == "l":
            key = L(int(m.group(2)))
        if key is None or not values.exists(key) or attempt >= MAX_RECOVERY_TRIES:
            self._reject(op.label, handles, f"update failed: {msg[:300]}")
            self._dead_keys.update(int(k) for k in values.keys())
            return [], []
        bad = [i for i, f in enumerate(factors) if key in f.keys()]
        self._reject(op.label, [handles[i] for i in bad], f"landmark {gtsam.Symbol(key).string()}: {msg[:300]}")
        self._dead_keys.add(int(key))
        bad_set = set(bad)
        return ([h for i, h in enumerate(handles) if i not in bad_set],
                [f for i, f in enumerate(factors) if i not in bad_set])

    def _reject(self, label: str, handles: list[int], reason: str) -> None:
        if not handles:
            return
        log.warning("%s: %d factor(s) not inserted: %s", label, len(handles), reason)
        self.failures.append(dict(label=label, handles=list(handles), reason=reason))
        with self._plan_lock:
            self._forget(handles)

    def _apply_remove(self, op: _Op) -> None:
        hs = np.asarray([h for h in op.remove if self._h_slot[h] >= 0], dtype=np.int64)
        if hs.size == 0:
            return
        slots = [int(s) for s in self._h_slot[hs]]
        self._h_slot[hs] = -1
        self._num_factors -= int(hs.size)
        t0 = time.perf_counter()
        try:
            result = self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), slots)
            unused = list(result.getUnusedKeys())
        except Exception as exc:
            log.warning("%s: iSAM2 update failed (%s); rebuilding", op.label, " ".join(str(exc).split())[:200])
            before = set(self._frames) | set(self._landmarks)
            self._rebuild(self._isam.getLinearizationPoint(), {}, kind="recovery")
            present = self._isam.getLinearizationPoint()
            unused = [X(f) for f in before if f in self._frames and not present.exists(X(f))]
            unused += [L(p) for p in self._landmarks if not present.exists(L(p))]
        removed = set(hs.tolist())
        self._drop_variables(unused)
        for f in [f for f, (h, _) in self._frame_prior.items() if h in removed]:
            del self._frame_prior[f]
        for p in [p for p, h in self._lm_prior.items() if h in removed]:
            del self._lm_prior[p]
        self._record("remove", time.perf_counter() - t0, 0)

    def _rebuild(self, values: gtsam.Values, replace: Mapping[int, object], kind: str,
                 extra: Mapping[int, object] | None = None, batch_steps: int = 0) -> None:
        """A new iSAM2 holding every factor the old one held (priors in `replace` swapped) and the planned
        factors `extra` (handle -> factor, not yet in iSAM2), from `values`.

        `batch_steps`: Gauss-Newton steps taken on the graph before iSAM2 is built, each a plain linearise
        and multifrontal solve (`GaussianFactorGraph.optimize`), so iSAM2 is built once, linearised at the
        last step's values. The same steps as that many iSAM2 rebuilds (a re-seed of the tour: errors equal
        to 1e-12), cheaper: no Bayes tree to keep, no estimate to read back, no iSAM2 to tear down (tour,
        2,600 frames: 0.37 s a step against 0.46 s for an iSAM2 batch, plus ~0.1 s of teardown each).

        Should the batch solve throw on a landmark (e.g. one a Sim(3) re-seed left without a usable
        observation), that landmark's factors are left out (recorded in `failures`) and the rebuild is
        tried again, up to MAX_REBUILD_DROPS landmarks.
        """
        held = self._isam.getFactorsUnsafe()
        n = self._n_handles
        dropped = 0
        steps: list[float] = []  # seconds of each batch step
        while True:
            live = np.nonzero(self._h_slot[:n] >= 0)[0]
            graph, slot_of = self._rebuild_graph(held, live, replace)
            added = np.array([h for h in (extra or {}) if self._h_live[h]], dtype=np.int64)
            first_added = graph.size()
            for h in added.tolist():  # a planned factor re-centred by `replace` (a folded retirement's anchor)
                graph.push_back(replace.get(h, extra[h]))
            isam = gtsam.ISAM2(self._params())
            t0 = time.perf_counter()
            if not graph.size():
                break
            keys = set(graph.keyVector())
            missing = [k for k in keys if not values.exists(k)]
            if missing:
                raise BackendError(f"rebuild: no value for {[gtsam.Symbol(k).string() for k in missing[:5]]}")
            try:
                seed, steps = _subset(values, keys), []
                for _ in range(batch_steps):  # null slots (removed factors) linearise to nothing
                    t1 = time.perf_counter()
                    seed = seed.retract(graph.linearize(seed).optimize())
                    steps.append(time.perf_counter() - t1)
                t0 = time.perf_counter()
                result = isam.update(graph, seed, self._root_params(keys))
            except Exception as exc:
                msg = " ".join(str(exc).split())
                m = _SYMBOL_RE.search(str(exc))
                if not m or m.group(1) != "l" or dropped >= MAX_REBUILD_DROPS:
                    raise BackendError(f"rebuilding iSAM2 failed: {msg[:300]}") from exc
                self._drop_landmark(int(m.group(2)), live, f"{kind}: {msg[:300]}")
                dropped += 1
                continue
            index = np.asarray(result.getNewFactorsIndices(), dtype=np.int64)  # one per graph entry, nulls too
            self._h_slot[live] = index[slot_of]
            self._h_slot[added] = index[first_added:first_added + added.size]
            self._num_factors += int(added.size)
            break
        self._isam = isam
        for seconds in steps:
            self._record(kind, seconds, int(graph.size()))
        self._record(kind, time.perf_counter() - t0, int(graph.size()))

    def _rebuild_graph(self, held: gtsam.NonlinearFactorGraph, live: np.ndarray, replace: Mapping[int, object]
                       ) -> tuple[gtsam.NonlinearFactorGraph, np.ndarray]:
        """The factors a rebuild keeps: handles `live`, priors swapped by `replace` (handle -> factor). Returns
        the graph and, per live handle, its entry in it.

        Usually a copy of iSAM2's own factor list (C++, milliseconds) with the slots that are no longer live
        emptied: the slots, and so the handle -> slot map, stay as they are, and building the graph costs
        no Python loop over every factor (230,000 push_backs took 1.1 s of a 4.9 s re-seed on the tour's
        200-keyframe region). Once the empty slots outnumber the factors it is compacted instead (one push
        per factor, in slot order) so that the list does not grow with every factor ever removed."""
        slots = self._h_slot[live]
        if held.size() <= COMPACT_RATIO * max(int(live.size), 1):
            graph = gtsam.NonlinearFactorGraph(held)
            kept = np.zeros(held.size(), dtype=bool)
            kept[slots] = True
            for s in np.flatnonzero(~kept).tolist():
                graph.remove(s)  # removed by this rebuild's caller (or already empty)
            for h, f in replace.items():
                if h < self._h_slot.shape[0] and self._h_slot[h] >= 0:
                    graph.replace(int(self._h_slot[h]), f)
            return graph, slots
        order = np.argsort(slots, kind="stable")
        graph = gtsam.NonlinearFactorGraph()
        for h in live[order].tolist():
            f = replace.get(h)
            graph.push_back(f if f is not None else held.at(int(self._h_slot[h])))
        slot_of = np.empty(live.size, dtype=np.int64)
        slot_of[order] = np.arange(live.size)
        return graph, slot_of

    def _root_params(self, keys: set[int] | None = None) -> gtsam.ISAM2UpdateParams:
        """Update parameters that keep the newest ROOT_FRAMES frames at the Bayes tree's root: the next
        batches touch them, and a batch re-eliminates the path from what it touches to the root."""
        params = gtsam.ISAM2UpdateParams()
        newest = [X(f) for f in sorted(self._frames)[-ROOT_FRAMES:] if keys is None or X(f) in keys]
        if newest:
            group = gtsam.KeyGroupMap()
            for k in newest:
                group.insert2(k, 1)
            params.constrainedKeys = group
        return params

    def _drop_landmark(self, pid: int, live: np.ndarray, reason: str) -> None:
        """Leave a landmark out of a rebuild: its factors leave the graph (recorded as failures)."""
        key = L(pid)
        hs = live[(self._h_keys[live] == key).any(axis=1)]
        log.warning("rebuild: landmark l%d left out (%d factors): %s", pid, hs.size, reason[:160])
        self._h_slot[hs] = -1
        self._num_factors -= int(hs.size)
        self._reject("rebuild", hs.tolist(), f"landmark l{pid}: {reason}")
        self._landmarks.pop(pid, None)
        self._lm_prior.pop(pid, None)
        self._dead_keys.add(int(key))
        if self._initial.exists(key):
            self._initial.erase(key)
