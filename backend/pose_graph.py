"""A Sim(3) pose graph over keyframes (GTSAM `Similarity3`, Levenberg-Marquardt): the loop correction.

Nodes: S_wc per keyframe (camera -> world, with a scale). Edges: odometry between consecutive keyframes
(the relative pose of the current estimate, scale 1, or, for frames that left iSAM2, the relative Sim(3)
they retired with: `measured`) and loop edges (relative Sim(3) from a loop detector, wrapped in a robust
kernel so one wrong loop cannot drag the graph; a PnP edge leaves the scale ratio free). The first keyframe
is held by a tight prior (gauge). The solution gives corrected T_wc and, per frame, the factor by which the
structure that frame hosts is scaled (`IsamBackend.reseed(poses, scales)` applies both).

Sim(3) as 4x4 matrices here: [[s R, t], [0, 1]], mapping p -> s R p + t (GTSAM's Similarity3(R, t', s) maps
p -> s (R p + t'), so t' = t / s).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import S as SYM

from dinovo_slam.types import LoopConstraint

GAUGE_SIGMA = 1e-6
MAX_ITERATIONS = 100
# A graph over more frames than REDUCE_ABOVE is solved over a subset: the frames a loop or an extra edge
# touches, the first and the last, and one every CHAIN_FRAMES along the odometry; each chain between two of
# them becomes one edge (its relative Sim(3)s composed, sigmas times sqrt(length)), and the frames inside a
# chain follow its two ends (the discrepancy spread along it). A long map's corrections then cost a graph of
# a tenth of its keyframes (4,500-frame tour: 0.83 s on average, 5.5 s at most, over every keyframe).
REDUCE_ABOVE = 400
CHAIN_FRAMES = 10


@dataclass
class PoseGraphSigmas:
    """Per-edge standard deviations: rotation (rad), translation (map units), log-scale."""

    odom_rot: float = 0.01
    odom_trans: float = 0.05
    odom_scale: float = 0.01
    loop_rot: float = 0.01
    loop_trans: float = 0.05
    loop_scale: float = 0.01
    loop_huber_k: float = 3.0  # in sigmas
    free_scale: float = 1.0  # log-scale sigma of a loop that does not measure scale (a PnP pose)

    def odom(self) -> np.ndarray:
        return np.array([self.odom_rot] * 3 + [self.odom_trans] * 3 + [self.odom_scale])

    def loop(self, measures_scale: bool = True) -> np.ndarray:
        return np.array([self.loop_rot] * 3 + [self.loop_trans] * 3
                        + [self.loop_scale if measures_scale else self.free_scale])


@dataclass
class PoseGraphResult:
    poses_wc: dict[int, np.ndarray]  # corrected T_wc (rigid, 4x4)
    scales: dict[int, float]  # per frame: factor for the structure it hosts
    error_before: float
    error_after: float
    iterations: int
    loop_residuals: list[float] = field(default_factory=list)  # whitened norm of each loop edge after solving
    nodes: int = 0  # variables solved for (the reduced graph's nodes; every frame of a small graph)


def to_similarity3(M: np.ndarray) -> gtsam.Similarity3:
    return to_similarity3_many(M)[0]


def to_similarity3_many(M: np.ndarray) -> list[gtsam.Similarity3]:
    """`to_similarity3` for a stack (n, 4, 4), with the determinants and SVDs batched (a pose graph over
    thousands of keyframes spent most of its time converting them one by one)."""
    M = np.asarray(M, float).reshape(-1, 4, 4)
    det = np.linalg.det(M[:, :3, :3])
    s = np.cbrt(det)
    bad = ~(np.isfinite(s) & (s > 0))
    if bad.any():
        raise ValueError(f"not a Sim(3) matrix (det {det[bad][0]})")
    U, _, Vt = np.linalg.svd(M[:, :3, :3] / s[:, None, None])  # re-orthonormalise
    R = U @ Vt
    t = M[:, :3, 3] / s[:, None]
    return [gtsam.Similarity3(gtsam.Rot3(R[k]), t[k], float(s[k])) for k in range(len(M))]


def from_similarity3(S: gtsam.Similarity3) -> np.ndarray:
    s = float(S.scale())
    M = np.eye(4)
    M[:3, :3] = s * S.rotation().matrix()
    M[:3, 3] = s * np.asarray(S.translation())
    return M


def constraint_matrix(c: LoopConstraint) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = c.scale * np.asarray(c.rotation)
    M[:3, 3] = np.asarray(c.translation)
    return M


def optimize_pose_graph(poses_wc: Mapping[int, np.ndarray], loops: Sequence[LoopConstraint],
                        sigmas: PoseGraphSigmas | None = None,
                        extra_edges: Sequence[tuple[int, int, np.ndarray]] = (),
                        measured: Mapping[tuple[int, int], np.ndarray] | None = None) -> PoseGraphResult:
    """Solve the Sim(3) pose graph: odometry edges from `poses_wc` (consecutive frame ids), loop edges.

    `extra_edges`: more odometry-like edges (i, j, 4x4 relative Sim(3)) with odometry sigmas.
    `measured`: (a, b) -> relative Sim(3) S_a^-1 S_b that replaces the odometry the estimate implies
    between consecutive frames a, b (the retired map's own measurements: `IsamBackend.pose_graph_edges`);
    pairs that are not consecutive are added as odometry-like edges. ValueError if a loop or a measured
    edge names a frame not in `poses_wc`.
    """
    sig = sigmas or PoseGraphSigmas()
    frames = sorted(int(f) for f in poses_wc)
    if len(frames) < 2:
        raise ValueError("pose graph needs at least two frames")
    known = set(frames)
    for c in loops:
        if c.frame_i not in known or c.frame_j not in known:
            raise ValueError(f"loop {c.frame_i}-{c.frame_j}: frame not in the pose graph")
    measured = {(int(a), int(b)): np.asarray(M, float) for (a, b), M in (measured or {}).items()}
    for a, b in measured:
        if a not in known or b not in known:
            raise ValueError(f"measured edge {a}-{b}: frame not in the pose graph")
    stack = np.stack([np.asarray(poses_wc[f], float) for f in frames])
    rel = np.linalg.inv(stack[:-1]) @ stack[1:]  # the estimate's odometry, unless measured
    consecutive = list(zip(frames[:-1], frames[1:]))
    for k, ab in enumerate(consecutive):
        if ab in measured:
            rel[k] = measured[ab]
    pairs = set(consecutive)
    extra = [(a, b, M) for (a, b), M in measured.items() if (a, b) not in pairs]
    more = [*extra_edges, *extra]
    nodes_at = _nodes(frames, [(c.frame_i, c.frame_j) for c in loops] + [(int(a), int(b)) for a, b, _ in more])
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    node_frames = [frames[k] for k in nodes_at]
    nodes = to_similarity3_many(stack[nodes_at])
    for f, S in zip(node_frames, nodes):
        values.insert(SYM(f), S)
    graph.add(gtsam.PriorFactorSimilarity3(SYM(frames[0]), nodes[0],
                                           gtsam.noiseModel.Isotropic.Sigma(7, GAUGE_SIGMA)))
    chains = [_chain(rel, a, b) for a, b in zip(nodes_at[:-1], nodes_at[1:])]  # per node pair, a -> each frame
    edges = [*zip(node_frames[:-1], node_frames[1:]), *[(int(a), int(b)) for a, b, _ in more]]
    lengths = [b - a for a, b in zip(nodes_at[:-1], nodes_at[1:])] + [1] * len(more)
    mats = np.concatenate([np.asarray([c[-1] for c in chains], float).reshape(-1, 4, 4),
                           np.asarray([M for *_, M in more], float).reshape(-1, 4, 4)])
    for (a, b), n, S in zip(edges, lengths, to_similarity3_many(mats)):
        graph.add(gtsam.BetweenFactorSimilarity3(SYM(a), SYM(b), S,
                                                 gtsam.noiseModel.Diagonal.Sigmas(sig.odom() * np.sqrt(n))))
    huber = gtsam.noiseModel.mEstimator.Huber.Create(sig.loop_huber_k)
    loop_noise = {m: gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(sig.loop(m)))
                  for m in (True, False)}
    loop_factors = []
    measured_loops = to_similarity3_many(np.stack([constraint_matrix(c) for c in loops])) if loops else []
    for c, S in zip(loops, measured_loops):  # converted in one batch: one call per loop took a third of a solve
        fac = gtsam.BetweenFactorSimilarity3(SYM(c.frame_i), SYM(c.frame_j), S, loop_noise[c.measures_scale])
        graph.add(fac)
        loop_factors.append(fac)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(MAX_ITERATIONS)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    before = graph.error(values)
    result = opt.optimize()
    # gtsam's Similarity3.matrix() is [R t; 0 1/s] (t unscaled): as [[s R, s t], [0, 1]], read in one stack
    solved = np.stack([result.atSimilarity3(SYM(f)).matrix() for f in node_frames])
    s_nodes = 1.0 / solved[:, 3, 3]
    M_nodes = np.zeros_like(solved)
    M_nodes[:, :3, :3] = solved[:, :3, :3] * s_nodes[:, None, None]
    M_nodes[:, :3, 3] = solved[:, :3, 3] * s_nodes[:, None]
    M_nodes[:, 3, 3] = 1.0
    M_all = _fill_chains(M_nodes, nodes_at, chains, len(frames))
    s_all = np.cbrt(np.linalg.det(M_all[:, :3, :3]))
    P_all = M_all.copy()
    P_all[:, :3, :3] /= s_all[:, None, None]
    poses = dict(zip(frames, P_all))
    scales = dict(zip(frames, s_all.tolist()))
    white = {m: gtsam.noiseModel.Diagonal.Sigmas(sig.loop(m)) for m in (True, False)}
    residuals = []
    for c, fac in zip(loops, loop_factors):
        Si, Sj = result.atSimilarity3(fac.keys()[0]), result.atSimilarity3(fac.keys()[1])
        err = fac.measured().localCoordinates(Si.between(Sj))
        residuals.append(float(np.linalg.norm(white[c.measures_scale].whiten(err))))
    return PoseGraphResult(poses, scales, float(before), float(graph.error(result)), int(opt.iterations()),
                           residuals, len(node_frames))


def _nodes(frames: list[int], touched: Sequence[tuple[int, int]]) -> list[int]:
    """Indices into `frames` of the pose graph's nodes: every frame of a small graph; of a large one the first
    and the last, the frames an edge other than odometry touches, and one every CHAIN_FRAMES."""
    if len(frames) <= REDUCE_ABOVE:
        return list(range(len(frames)))
    must = {f for ab in touched for f in ab}
    out = [0]
    for k in range(1, len(frames)):
        if frames[k] in must or k - out[-1] >= CHAIN_FRAMES or k == len(frames) - 1:
            out.append(k)
    return out


def _chain(rel: np.ndarray, a: int, b: int) -> list[np.ndarray]:
    """The relative Sim(3)s from frame index a to each of a+1 .. b (a < b): the odometry, composed; the last
    is the chain's edge."""
    out = [rel[a].copy()]
    for k in range(a + 1, b):
        out.append(out[-1] @ rel[k])
    return out


def _fill_chains(M_nodes: np.ndarray, nodes_at: list[int], chains: list[list[np.ndarray]], n: int) -> np.ndarray:
    """Every frame's solved Sim(3) (4x4, [[s R, t], [0, 1]]): the nodes' as solved; a frame inside a chain
    a..b is placed by the odometry from a, plus the share (k - a) / (b - a) of the discrepancy that
    placement leaves at b (in a Sim(3) log), so the chain joins both of its solved ends. The exponentials
    of all frames are one array operation (one gtsam call per frame took 8.7 s of the tour's corrections)."""
    out = np.zeros((n, 4, 4))
    out[nodes_at] = M_nodes
    ks: list[int] = []
    starts: list[np.ndarray] = []
    shares: list[np.ndarray] = []
    long = [k for k, (ia, ib) in enumerate(zip(nodes_at[:-1], nodes_at[1:])) if ib - ia >= 2]
    if not long:
        return out
    ends = np.stack([chains[k][-1] for k in long])
    gaps = np.linalg.inv(M_nodes[long] @ ends) @ M_nodes[[k + 1 for k in long]]  # batched, as the logs'
    misses = [gtsam.Similarity3.Logmap(S) for S in to_similarity3_many(gaps)]  # conversions
    for k, miss in zip(long, misses):
        ia, ib, Ma, chain = nodes_at[k], nodes_at[k + 1], M_nodes[k], chains[k]
        inner = np.arange(ia + 1, ib)
        ks.extend(inner.tolist())
        starts.append(Ma @ np.asarray(chain[:-1]))  # odometry placement of a+1 .. b-1
        shares.append(((inner - ia) / (ib - ia))[:, None] * np.asarray(miss)[None, :])
    if ks:
        out[ks] = np.concatenate(starts) @ sim3_exp(np.concatenate(shares))
    return out


def _skew(w: np.ndarray) -> np.ndarray:
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return K


def sim3_exp(v: np.ndarray) -> np.ndarray:
    """gtsam's `Similarity3.Expmap` for a stack of tangent vectors (n, 7) = (rotation, translation,
    log-scale), as (n, 4, 4) matrices [[s R, t], [0, 1]] (from_similarity3's form): Rodrigues for R, Eade's
    V matrix of Sim(3) for the translation, with gtsam's series near zero rotation and zero scale."""
    v = np.asarray(v, dtype=np.float64).reshape(-1, 7)
    w, u, lam = v[:, :3], v[:, 3:6], v[:, 6]
    th2 = (w * w).sum(axis=1)
    th = np.sqrt(th2)
    rot = th2 > 1e-9
    th2_ = np.where(rot, th2, 1.0)
    X = np.where(rot, np.sin(th) / np.where(rot, th, 1.0), 1.0)
    Y = np.where(rot, (1.0 - np.cos(th)) / th2_, 0.5 - th2 / 24.0)
    Z = np.where(rot, (1.0 - X) / th2_, 1.0 / 6.0 - th2 / 120.0)
    W = np.where(rot, (0.5 - Y) / th2_, 1.0 / 24.0 - th2 / 720.0)
    l2, l3, e = lam * lam, lam * lam * lam, np.exp(-lam)
    scl = l2 > 1e-9
    lam_, l2_, l3_ = np.where(scl, lam, 1.0), np.where(scl, l2, 1.0), np.where(scl, l3, 1.0)
    A = np.where(scl, (1.0 - e) / lam_, 1.0 - lam / 2.0 + l2 / 6.0)
    alpha = np.where(scl, 1.0 / (1.0 + th2 / l2_), 0.0)
    beta = np.where(scl, (e - 1.0 + lam) / l2_, 0.5 - lam / 6.0 + l2 / 24.0 - l3 / 120.0)
    mu = np.where(scl, (1.0 - lam + 0.5 * l2 - e) / l3_, 1.0 / 6.0 - lam / 24.0 + l2 / 120.0 - l3 / 720.0)
    gamma, upsilon = Y - lam * Z, Z - lam * W
    B = alpha * (beta - gamma) + gamma
    C = alpha * (mu - upsilon) + upsilon
    K = _skew(w)
    KK = K @ K
    eye = np.eye(3)
    V = A[:, None, None] * eye + B[:, None, None] * K + C[:, None, None] * KK
    R = eye + X[:, None, None] * K + Y[:, None, None] * KK
    s = np.exp(lam)
    out = np.zeros((v.shape[0], 4, 4))
    out[:, :3, :3] = s[:, None, None] * R
    out[:, :3, 3] = s[:, None] * np.einsum("nij,nj->ni", V, u)
    out[:, 3, 3] = 1.0
    return out
