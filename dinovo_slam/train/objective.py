"""The training objective of DINO-VO on one clip: the frontend unrolled, then pose, flow and prior-weight losses.

The unrolled frontend is DPVO's training graph: patches chosen grid-random on every frame, edges from each
patch to the frames within `edge_radius` of its host, poses started at the second frame's pose (the first two
are fixed at the ground truth, which also fixes the scale), inverse depths at 0.5 (the paper's
initialisation); the first `init_frames` are optimised for `init_iterations` (DPVO: 8), then one frame
joins per iteration. Each iteration: correlation ->
update operator (flow correction, weight) -> two Gauss-Newton steps of the differentiable bundle adjustment.

Losses (weights 10 / 0.1 / 10 in the paper), each iteration weighted by gamma^(iterations - 1 - k):
- pose: geodesic error (translation + rotation) of the relative poses of all active frame pairs (clamped);
- flow: distance of every edge's reprojected patch centre from the ground-truth correspondence (poses and depth
  give it), where the point is in front of the target camera and inside its image;
- inverse depth (only with `depth_weight` > 0, not in the paper: a network trained from scratch has no
  Depth Anything head): scale-invariant L1 against the ground truth (`_depth_loss`);
- matching (only with `match_weight` > 0, not in the paper: a network trained from scratch has no DINOv2
  features): cross-entropy of each patch centre's correlation over a window of the target's matching map
  around its true correspondence (`_match_loss`). Without it the tiny network's matching features stayed
  uninformative (the true match was the best of a 13x13 window for 1.5 % of points, chance 5.3 %; raw image
  patches 57 %: RESULTS.md, fifteenth round), so the update operator had nothing to correct from;
- prior weight (distillation): the prior head at each patch against the posterior weights the update operator
  gives the patch's projections into its neighbouring frames (host +- 1) at the last iteration; patches with no
  such edge (zero weight) are dropped, and of the patches whose target is below 0.1, one tenth is kept as
  negatives.
Before `structure_only_steps` every pose is the ground truth and fixed: only structure (depth) is learnt and
there is no pose loss (DPVO's first training phase).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..frontend.ba import bundle_adjust
from ..frontend.correlation import patch_features, pyramid, correlation
from ..frontend.lie import se3_exp, se3_inv, se3_log
from ..frontend.projective import transform_and_project, unproject_patches
from ..frontend.selector import select_patches
from .clips import Clip
from .flow_gt import induced_flow

STRIDE = 4  # feature maps are at 1/4 resolution
SCENE_MEDIAN_DEPTH = 2.0  # clips are rescaled so that frame 0's median depth is this (inverse depth 0.5)
INIT_INV_DEPTH = 0.5  # the paper: every patch at inverse depth 0.5 during initialisation
MAX_FLOW_ERROR = 32.0  # feature-map pixels; larger flow errors are clamped (a lost patch must not dominate)
MAX_POSE_ERROR = 1.0  # per frame pair, metres (normalised scene) + radians
NEGATIVE_FRACTION = 0.1  # of the low-weight distillation targets, this fraction is kept
LOW_WEIGHT = 0.1


@dataclass
class ObjectiveConfig:
    patches_per_frame: int = 96
    selector_cell: int = 8
    edge_radius: int = 6  # edges from a patch to frames within this many frames of its host
    init_frames: int = 8
    init_iterations: int = 8  # iterations on the initial frames before the next one joins (DPVO: 8)
    iterations: int = 18
    ba_iters: int = 2
    gamma: float = 0.9
    pose_weight: float = 10.0
    flow_weight: float = 0.1
    prior_weight_weight: float = 10.0
    depth_weight: float = 0.0  # the inverse depth head against the ground truth (0: the paper, see _depth_loss)
    match_weight: float = 0.0  # the matching features against the true correspondences (0: the paper, _match_loss)
    # where a joining frame's pose starts: "previous" (DPVO's training: the previous frame's estimate) or
    # "motion" (what inference does: the damped constant-velocity prediction from the last two estimates)
    join_pose: str = "previous"
    join_damping: float = 0.5
    structure_only_steps: int = 1000


def _join_pose(poses_cw: Tensor, n: int, cfg: ObjectiveConfig) -> Tensor:
    """The starting pose (world to camera) of frame n as it joins (see ObjectiveConfig.join_pose)."""
    if cfg.join_pose == "previous" or n < 2:
        return poses_cw[n - 1]
    if cfg.join_pose != "motion":
        raise ValueError(f"join_pose={cfg.join_pose!r}: expected previous or motion")
    delta = poses_cw[n - 1] @ se3_inv(poses_cw[n - 2])
    return se3_exp(cfg.join_damping * se3_log(delta)) @ poses_cw[n - 1]


def _patch_grid(P: int, like: Tensor) -> Tensor:
    r = P // 2
    d = torch.arange(-r, P - r, dtype=like.dtype, device=like.device)
    gy, gx = torch.meshgrid(d, d, indexing="ij")
    return torch.stack([gx, gy], dim=-1)  # (P, P, 2): row a, column b


def _project_grid(poses_cw: Tensor, xy: Tensor, invd: Tensor, K: Tensor, ii: Tensor, jj: Tensor, kk: Tensor,
                  P: int) -> Tensor:
    """(E, P, P, 2): every pixel of each edge's patch (one inverse depth per patch) in the edge's target."""
    grid = _patch_grid(P, xy)
    E = kk.numel()
    pix = (xy[kk][:, None, None, :] + grid).reshape(-1, 2)
    Pts = unproject_patches(pix, invd[kk].repeat_interleave(P * P), K)
    rep = lambda t: t.repeat_interleave(P * P)  # noqa: E731
    idx = torch.arange(E * P * P, device=xy.device)
    coords, _, _ = transform_and_project(poses_cw, Pts, K, rep(ii), rep(jj), idx)
    return coords.reshape(E, P, P, 2)


def _pose_error(poses_cw: Tensor, gt_cw: Tensor, n: int) -> Tensor:
    """Mean geodesic error (metres + radians) of the relative poses of all pairs among the first n frames."""
    i, j = torch.triu_indices(n, n, offset=1, device=poses_cw.device)
    rel = poses_cw[j] @ se3_inv(poses_cw[i])
    rel_gt = gt_cw[j] @ se3_inv(gt_cw[i])
    xi = se3_log(se3_inv(rel_gt) @ rel)
    # clamped per pair: a diverged estimate early in training must not drown the rest of the signal
    return (xi[:, :3].norm(dim=-1) + xi[:, 3:].norm(dim=-1)).clamp(max=MAX_POSE_ERROR).mean()


def _edges(host: Tensor, n: int, radius: int, start: int = 0) -> tuple[Tensor, Tensor, Tensor]:
    """Edges (ii, jj, kk) of patches hosted in frames < n to frames < n within `radius`, with target >= start
    or host >= start (the ones a new frame adds)."""
    frames = torch.arange(n, device=host.device)
    kk, jj = torch.meshgrid(torch.arange(host.numel(), device=host.device), frames, indexing="ij")
    kk, jj = kk.flatten(), jj.flatten()
    ii = host[kk]
    keep = (ii < n) & (ii != jj) & ((ii - jj).abs() <= radius) & ((jj >= start) | (ii >= start))
    return ii[keep], jj[keep], kk[keep]


@dataclass
class IterationTrace:
    """What one unrolled iteration measured (the learning ladder's figures; `clip_loss(trace=...)`).

    `start_epe_px`: mean end-point error of the projections the iteration's update started from;
    `target_epe_px`: mean end-point error of the update operator's predicted correspondences (reprojection +
    delta) against the ground-truth induced flow, 1/4-resolution pixels, over the visible edges;
    `reprojection_epe_px`: the same for the reprojection after the bundle adjustment; `weight` / `error`:
    per visible edge, the mean predicted confidence and the predicted correspondence's true error.
    """
    iteration: int
    edges: int
    start_epe_px: float  # the projection the update started from (before its delta)
    target_epe_px: float
    reprojection_epe_px: float
    weight: Tensor
    error: Tensor


def clip_loss(net: nn.Module, clip: Clip, step: int, cfg: ObjectiveConfig,
              generator: torch.Generator | None = None,
              trace: list[IterationTrace] | None = None) -> tuple[Tensor, dict[str, float]]:
    model = net.module if hasattr(net, "module") else net
    device = next(model.parameters()).device
    images = clip.images.to(device)
    T = images.shape[0]
    feats = model.extract(images)
    fmap, cmap = feats.fmap, feats.cmap
    h, w = fmap.shape[-2:]
    P = model.net_config.patch_size

    # scale normalisation: monocular scale is arbitrary; this keeps depths near the 0.5 initialisation
    depths = clip.depths.to(device).double()
    valid_d = depths[0] > 0
    s = SCENE_MEDIAN_DEPTH / depths[0][valid_d].median() if valid_d.any() else depths.new_tensor(1.0)
    depths = depths * s
    gt_wc = clip.poses_wc.to(device).double().clone()
    gt_wc[:, :3, 3] *= s
    gt_cw = se3_inv(gt_wc)
    K = clip.intrinsics.to(device).double()
    K4 = torch.stack([K[0] / STRIDE, K[1] / STRIDE, (K[2] + 0.5) / STRIDE - 0.5, (K[3] + 0.5) / STRIDE - 0.5])

    # patches: grid-random over map pixels with ground-truth depth (training mode of the selector)
    xy_l, host_l = [], []
    depth_small = torch.nn.functional.max_pool2d(-depths[:, None].float(), STRIDE)[:, 0] < 0  # any depth>0
    prior_map = feats.prior if feats.prior is not None else torch.ones_like(fmap[:, :1])
    for f in range(T):
        xy = select_patches(prior_map[f, 0].detach().float(), cfg.patches_per_frame, cfg.selector_cell, "grid",
                            stride=1, valid=depth_small[f], generator=generator)
        xy_l.append(xy.round())
        host_l.append(torch.full((xy.shape[0],), f, dtype=torch.long))
    xy = torch.cat(xy_l).to(device).double()
    host = torch.cat(host_l).to(device)
    M = xy.shape[0]
    ix, iy = xy[:, 0].long(), xy[:, 1].long()
    gmap = patch_features(fmap, host, xy, P)
    inp = cmap[host, :, iy, ix]
    prior_pred = feats.prior[host, 0, iy, ix] if feats.prior is not None else None
    levels = pyramid(fmap)

    # ground-truth depth of every patch centre (nearest full-resolution pixel)
    full_xy = (xy + 0.5) * STRIDE - 0.5
    H, W = depths.shape[1:]
    d_gt = depths[host, full_xy[:, 1].round().long().clamp(0, H - 1), full_xy[:, 0].round().long().clamp(0, W - 1)]

    structure_only = step < cfg.structure_only_steps
    poses = gt_cw.clone()
    if not structure_only:
        poses[2:] = gt_cw[1]
    invd = torch.full((M,), INIT_INV_DEPTH, dtype=torch.float64, device=device)
    n = min(cfg.init_frames, T)
    ii, jj, kk = _edges(host, n, cfg.edge_radius)
    hidden = torch.zeros(ii.numel(), model.update.dim, device=device, dtype=inp.dtype)

    flow_losses, pose_losses, weights_last = [], [], None
    for it in range(cfg.iterations):
        if it >= cfg.init_iterations and n < T:  # a new frame joins, at the previous estimate or the motion model's
            if not structure_only:
                poses = torch.cat([poses[:n], _join_pose(poses, n, cfg)[None], poses[n + 1:]])
            n += 1
            ni, nj, nk = _edges(host, n, cfg.edge_radius, start=n - 1)
            ii, jj, kk = torch.cat([ii, ni]), torch.cat([jj, nj]), torch.cat([kk, nk])
            hidden = torch.cat([hidden, hidden.new_zeros(ni.numel(), hidden.shape[1])])
        # truncated back-propagation (as RAFT does): each iteration learns from its own update and BA only,
        # which keeps the unrolled graph small and the gradients from compounding through diverging states
        poses, invd = poses.detach(), invd.detach()
        coords = _project_grid(poses, xy, invd, K4, ii, jj, kk, P)
        corr = correlation(gmap[kk], levels, coords.float(), jj)
        hidden, delta, weight = model.update(hidden, inp[kk], corr.to(inp.dtype), ii, jj, kk)
        centre = coords[:, P // 2, P // 2]
        target = centre + delta.double()
        fixed = torch.zeros(T, dtype=torch.bool, device=device)
        fixed[:2] = True
        if structure_only:
            fixed[:] = True
        active = torch.arange(T, device=device) < n
        fixed |= ~active
        poses, invd = bundle_adjust(poses, xy, invd, K4, ii, jj, kk, target, weight.double(), fixed,
                                    iterations=cfg.ba_iters)
        # flow: reprojection of the centres with the updated estimate vs the ground-truth correspondence
        Pc = unproject_patches(xy, invd, K4)
        est, _, _ = transform_and_project(poses, Pc, K4, ii, jj, kk)
        gt_xy, ok = induced_flow(full_xy[kk], d_gt[kk], gt_wc[ii], gt_wc[jj], K)  # per edge, full resolution
        # a point that leaves the target image cannot be matched there: neither loss nor measure
        ok &= (d_gt[kk] > 0) & (gt_xy[:, 0] >= 0) & (gt_xy[:, 0] <= W - 1) & (gt_xy[:, 1] >= 0) & \
            (gt_xy[:, 1] <= H - 1)
        gt_small = (gt_xy + 0.5) / STRIDE - 0.5
        err = (est - gt_small).norm(dim=-1).clamp(max=MAX_FLOW_ERROR)
        flow_losses.append(err[ok].mean() if ok.any() else err.sum() * 0)
        if trace is not None:
            with torch.no_grad():
                terr = (target - gt_small).norm(dim=-1)[ok]
                serr = (centre - gt_small).norm(dim=-1)[ok]
                mean = lambda x: float(x.mean()) if x.numel() else float("nan")  # noqa: E731
                trace.append(IterationTrace(it, int(ok.sum()), mean(serr), mean(terr), mean(err[ok]),
                                            weight.detach()[ok].float().mean(-1).cpu(), terr.float().cpu()))
        if not structure_only:
            pose_losses.append(_pose_error(poses, gt_cw, n))
        weights_last = (weight, ok)

    K_it = len(flow_losses)
    decay = [cfg.gamma ** (K_it - 1 - k) for k in range(K_it)]
    loss_flow = sum(g * l for g, l in zip(decay, flow_losses))
    loss_pose = sum(g * l for g, l in zip(decay, pose_losses)) if pose_losses else loss_flow * 0
    loss_pw = _prior_weight_loss(prior_pred, weights_last, ii, jj, kk, host, M, generator)
    loss = cfg.pose_weight * loss_pose + cfg.flow_weight * loss_flow + cfg.prior_weight_weight * loss_pw
    loss_depth = _depth_loss(feats.idepth, depths) if cfg.depth_weight > 0 and feats.idepth is not None else None
    if loss_depth is not None:
        loss = loss + cfg.depth_weight * loss_depth
    loss_match = None
    if cfg.match_weight > 0:
        ii0, jj0, kk0 = _edges(host, T, cfg.edge_radius)
        gt0, ok0 = induced_flow(full_xy[kk0], d_gt[kk0], gt_wc[ii0], gt_wc[jj0], K)
        ok0 &= d_gt[kk0] > 0
        loss_match = _match_loss(fmap, xy, kk0, jj0, (gt0 + 0.5) / STRIDE - 0.5, ok0, host, generator)
        loss = loss + cfg.match_weight * loss_match
    with torch.no_grad():
        final_flow = float(flow_losses[-1])
        pose_final = float(_pose_error(poses, gt_cw, T))
    return loss, {"pose": float(loss_pose.detach()), "flow": float(loss_flow.detach()),
                  "prior_weight": float(loss_pw.detach()),
                  "depth": float(loss_depth.detach()) if loss_depth is not None else 0.0,
                  "match": float(loss_match.detach()) if loss_match is not None else 0.0,
                  "flow_px_last": final_flow, "pose_err_last": pose_final, "edges": float(ii.numel())}


def _depth_loss(pred: Tensor, depths: Tensor) -> Tensor:
    """Mean |p / mean(p) - g / mean(g)| over the map pixels with ground truth, per frame: the predicted inverse
    depth `pred` (T, 1, h, w) against the ground truth (T, H, W metres, 0 = none) averaged into the 1/4 grid.
    Scale-invariant because the frontend only uses the prediction up to a scale (its depth prior rescales it
    to the window's depths). The paper's depth head is Depth Anything v2's and needs no such loss; a network
    trained from scratch has no depth at all without it."""
    valid_full = (depths > 0).to(pred.dtype)[:, None]
    inv = torch.where(depths > 0, 1.0 / depths.clamp(min=1e-6), torch.zeros_like(depths)).to(pred.dtype)[:, None]
    cover = torch.nn.functional.avg_pool2d(valid_full, STRIDE)
    gt = torch.nn.functional.avg_pool2d(inv, STRIDE) / cover.clamp(min=1e-6)
    h, w = pred.shape[-2:]
    gt, valid = gt[..., :h, :w], (cover > 0.5)[..., :h, :w]
    if not valid.any():
        return pred.sum() * 0
    v = valid.to(pred.dtype)
    count = v.sum(dim=(1, 2, 3), keepdim=True).clamp(min=1)
    p_mean = (pred * v).sum(dim=(1, 2, 3), keepdim=True) / count
    g_mean = (gt * v).sum(dim=(1, 2, 3), keepdim=True) / count
    err = (pred / p_mean.clamp(min=1e-6) - gt / g_mean.clamp(min=1e-6)).abs()
    return err[valid].mean()


MATCH_RADIUS = 4  # the loss window is (2r+1)^2 map pixels, the update operator's 7x7 and a margin
MATCH_JITTER = 2  # the window's centre is the true match moved by up to this many pixels (no fixed position)


def _match_loss(fmap: Tensor, xy: Tensor, kk: Tensor, jj: Tensor, gt_small: Tensor, ok: Tensor, host: Tensor,
                generator: torch.Generator | None, radius: int = MATCH_RADIUS) -> Tensor:
    """Cross-entropy of the correlation of each edge's patch centre over a (2r+1)^2 window of its target's
    matching map, against the true correspondence `gt_small` (1/4-resolution pixels; bilinear weights on
    its four neighbouring pixels). The score is the correlation's own dot product, so the loss trains the
    number the update operator reads (up to the fixed 1/sqrt(C)). Window pixels off the map are excluded; edges whose true match is off
    the map or not `ok` are dropped."""
    N, C, h, w = fmap.shape
    inside = ok & (gt_small[:, 0] >= 0) & (gt_small[:, 0] <= w - 1) & (gt_small[:, 1] >= 0) & \
        (gt_small[:, 1] <= h - 1)
    if not bool(inside.any()):
        return fmap.sum() * 0
    kk, jj, g = kk[inside], jj[inside], gt_small[inside]
    E = kk.numel()
    jitter = torch.randint(-MATCH_JITTER, MATCH_JITTER + 1, (E, 2), generator=generator).to(g.device)
    centre = g.floor().long() + jitter
    d = torch.arange(-radius, radius + 1, device=g.device)
    wx = centre[:, 0, None] + d  # (E, D)
    wy = centre[:, 1, None] + d
    valid = ((wy >= 0) & (wy < h))[:, :, None] & ((wx >= 0) & (wx < w))[:, None, :]  # (E, D y, D x)
    flat = (jj[:, None, None] * h + wy.clamp(0, h - 1)[:, :, None]) * w + wx.clamp(0, w - 1)[:, None, :]
    table = fmap.permute(0, 2, 3, 1).reshape(N * h * w, C).float()
    src = fmap[host[kk], :, xy[kk, 1].long(), xy[kk, 0].long()].float()  # (E, C) the patch centres
    # scaled by 1/sqrt(C) (attention's convention) so that a fresh network's scores start near unit scale
    scores = torch.bmm(table[flat.reshape(-1)].reshape(E, -1, C), src[:, :, None])[..., 0] / C ** 0.5
    scores = scores.masked_fill(~valid.reshape(E, -1), float("-inf"))
    # the target: bilinear weights of the true position on its four pixels, in window coordinates
    D = 2 * radius + 1
    rel = g - (centre - radius).to(g.dtype)  # (E, 2) fractional position inside the window
    target = torch.zeros(E, D * D, dtype=scores.dtype, device=g.device)
    x0, y0 = rel[:, 0].floor(), rel[:, 1].floor()
    fx, fy = (rel[:, 0] - x0).to(scores.dtype), (rel[:, 1] - y0).to(scores.dtype)
    for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        cx, cy = (x0 + dx).long(), (y0 + dy).long()
        inwin = (cx >= 0) & (cx < D) & (cy >= 0) & (cy < D)
        idx = (cy.clamp(0, D - 1) * D + cx.clamp(0, D - 1))
        target.scatter_add_(1, idx[:, None], (wgt * inwin.to(wgt.dtype))[:, None])
    target = target * valid.reshape(E, -1).to(target.dtype)
    mass = target.sum(-1)
    keep = mass > 0.5  # the true position is (mostly) on the map and in the window
    if not bool(keep.any()):
        return fmap.sum() * 0
    target = target[keep] / mass[keep, None]
    logp = torch.log_softmax(scores[keep], dim=-1)
    return -(target * torch.nan_to_num(logp, neginf=0.0)).sum(-1).mean()


def _prior_weight_loss(prior_pred: Tensor | None, last: tuple[Tensor, Tensor] | None, ii: Tensor, jj: Tensor,
                       kk: Tensor, host: Tensor, M: int, generator: torch.Generator | None) -> Tensor:
    """L_pw = mean |w_pred - w_gt| over the patches with a distillation target (see the module docstring)."""
    if prior_pred is None or last is None:
        return torch.zeros((), device=host.device)
    weight, visible = last
    w = weight.detach().mean(dim=-1).to(prior_pred.dtype) * visible.to(prior_pred.dtype)
    near = (jj - ii).abs() == 1
    total = torch.zeros(M, dtype=w.dtype, device=w.device).index_add(0, kk[near], w[near])
    count = torch.zeros(M, dtype=w.dtype, device=w.device).index_add(0, kk[near], visible[near].to(w.dtype))
    target = total / count.clamp(min=1)
    keep = (count > 0) & (target > 0)
    low = keep & (target < LOW_WEIGHT)
    draw = torch.rand(M, generator=generator).to(w.device) < NEGATIVE_FRACTION
    keep &= ~low | draw
    if not keep.any():
        return prior_pred.sum() * 0
    return (prior_pred[keep] - target[keep]).abs().mean()
