"""Patch projection and the differentiable sparse bundle adjustment, against known answers and a
dense reference solve."""

import math
import time

import pytest
import torch

from dinovo_slam.frontend.ba import _solve_spd, bundle_adjust, linearize, reprojection_residuals
from dinovo_slam.frontend.lie import se3_exp, se3_inv, se3_log
from dinovo_slam.frontend.projective import relative_poses, transform_and_project, unproject_patches

f64 = torch.float64


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """These problems are tiny: intra-op threads only add overhead, and stall when the 2 cores are
    shared with other work."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


WIDTH, HEIGHT = 640.0, 480.0
INTRINSICS = [320.0, 310.0, 320.0, 240.0]


# ----------------------------------------------------------------------------------------------
# synthetic problems


def make_problem(frames=8, patches=50, dtype=f64, seed=0, step=0.25, per_frame_intrinsics=False):
    """Camera moving forward ``step`` per frame with small lateral / rotational jitter; patches at
    depths 2..10 hosted round-robin; an edge to every other frame that sees the patch; exact targets."""
    g = torch.Generator().manual_seed(seed)
    xi = torch.zeros(frames, 6, dtype=dtype)
    xi[:, 2] = step * torch.arange(frames, dtype=dtype)
    xi[:, :2] = 0.05 * torch.randn(frames, 2, generator=g, dtype=dtype)
    xi[:, 3:] = 0.02 * torch.randn(frames, 3, generator=g, dtype=dtype)
    xi[0] = 0.0
    poses = se3_inv(se3_exp(xi))  # T_cw; frame 0 at the origin
    if per_frame_intrinsics:
        K = torch.tensor(INTRINSICS, dtype=dtype) * (1 + 0.05 * torch.rand(frames, 4, generator=g, dtype=dtype))
    else:
        K = torch.tensor(INTRINSICS, dtype=dtype)
    host = torch.arange(patches) % frames
    xy = torch.stack(
        [
            40 + (WIDTH - 80) * torch.rand(patches, generator=g, dtype=dtype),
            40 + (HEIGHT - 80) * torch.rand(patches, generator=g, dtype=dtype),
        ],
        -1,
    )
    inv_depth = 1.0 / (2.0 + 8.0 * torch.rand(patches, generator=g, dtype=dtype))
    kk = torch.arange(patches).repeat_interleave(frames)
    jj = torch.arange(frames).repeat(patches)
    ii = host[kk]
    keep = ii != jj
    ii, jj, kk = ii[keep], jj[keep], kk[keep]
    P = unproject_patches(xy, inv_depth, K, host)
    coords, _, valid = transform_and_project(poses, P, K, ii, jj, kk)
    inside = valid & (coords[:, 0] > 0) & (coords[:, 0] < WIDTH) & (coords[:, 1] > 0) & (coords[:, 1] < HEIGHT)
    return dict(
        poses=poses, xy=xy, inv_depth=inv_depth, K=K, ii=ii[inside], jj=jj[inside], kk=kk[inside],
        target=coords[inside], weight=torch.ones(int(inside.sum()), 2, dtype=dtype),
    )


def perturb(p, fixed, seed=1, rot=0.01, trans=0.03, depth=0.1):
    g = torch.Generator().manual_seed(seed)
    N, dtype = p["poses"].shape[0], p["poses"].dtype
    xi = torch.cat([trans * torch.randn(N, 3, generator=g, dtype=dtype), rot * torch.randn(N, 3, generator=g, dtype=dtype)], -1)
    xi[fixed] = 0.0
    d = p["inv_depth"] * (1 + depth * torch.randn(p["inv_depth"].shape, generator=g, dtype=dtype))
    return se3_exp(xi) @ p["poses"], d


def run_ba(p, poses, inv_depth, fixed, **kw):
    return bundle_adjust(
        poses, p["xy"], inv_depth, p["K"], p["ii"], p["jj"], p["kk"], p["target"], p["weight"], fixed, **kw
    )


def pose_error(A, B):
    return se3_log(A @ se3_inv(B)).abs().max().item()


def fixed_mask(N, k):
    m = torch.zeros(N, dtype=torch.bool)
    m[:k] = True
    return m


# ----------------------------------------------------------------------------------------------
# an independent projection and a dense Gauss-Newton step (autograd Jacobian, dense solve)


def project_reference(poses, xy, inv_depth, K, ii, jj, kk):
    K = K if K.dim() == 2 else K.expand(poses.shape[0], 4)
    fx, fy, cx, cy = K[ii].unbind(-1)
    x, y = xy[kk].unbind(-1)
    P = torch.stack([(x - cx) / fx, (y - cy) / fy, torch.ones_like(x), inv_depth[kk]], -1)
    X = (poses[jj] @ torch.linalg.inv(poses[ii]) @ P[..., None])[..., 0]
    fx, fy, cx, cy = K[jj].unbind(-1)
    coords = torch.stack([fx * X[:, 0] / X[:, 2] + cx, fy * X[:, 1] / X[:, 2] + cy], -1)
    return coords, X[:, 2] / X[:, 3]


def dense_step(p, poses, inv_depth, fixed, optimize_depth=None, damping=1e-4, max_residual=128.0,
               min_depth=0.1, min_inv_depth=1e-4, max_inv_depth=10.0):
    N, M = poses.shape[0], inv_depth.shape[0]
    free_p = torch.nonzero(~fixed)[:, 0]
    free_d = torch.arange(M) if optimize_depth is None else torch.nonzero(optimize_depth)[:, 0]
    n, m = len(free_p), len(free_d)
    ii, jj, kk, target = p["ii"], p["jj"], p["kk"], p["target"]
    coords, z = project_reference(poses, p["xy"], inv_depth, p["K"], ii, jj, kk)
    r0 = target - coords
    keep = (z > min_depth) & (r0.norm(dim=-1) < max_residual) & (ii != jj)
    w = p["weight"][keep].reshape(-1)
    Sp = torch.zeros(N, n, dtype=poses.dtype)
    Sp[free_p, torch.arange(n)] = 1.0
    Sd = torch.zeros(M, m, dtype=poses.dtype)
    Sd[free_d, torch.arange(m)] = 1.0

    def residual(theta):
        xi = Sp @ theta[: 6 * n].view(n, 6)
        d = inv_depth + Sd @ theta[6 * n :]
        c, _ = project_reference(se3_exp(xi) @ poses, p["xy"], d, p["K"], ii, jj, kk)
        return (target - c)[keep].reshape(-1)

    theta0 = torch.zeros(6 * n + m, dtype=poses.dtype)
    J = torch.autograd.functional.jacobian(residual, theta0)
    r = residual(theta0)
    H = J.T @ (w[:, None] * J)
    g = J.T @ (w * r)
    D = torch.full((6 * n + m,), damping, dtype=poses.dtype)
    D[: 6 * n] += damping * torch.diagonal(H)[: 6 * n]
    delta = torch.linalg.solve(H + torch.diag(D), -g)
    new_poses = se3_exp(Sp @ delta[: 6 * n].view(n, 6)) @ poses
    new_d = inv_depth.clone()
    new_d[free_d] = (inv_depth[free_d] + delta[6 * n :]).clamp(min_inv_depth, max_inv_depth)
    return new_poses, new_d


# ----------------------------------------------------------------------------------------------
# projection


def test_unproject_known_values():
    K = torch.tensor([100.0, 200.0, 50.0, 40.0], dtype=f64)
    P = unproject_patches(torch.tensor([[150.0, 240.0], [50.0, 40.0]], dtype=f64), torch.tensor([0.5, 0.0], dtype=f64), K)
    assert torch.equal(P, torch.tensor([[1.0, 1.0, 1.0, 0.5], [0.0, 0.0, 1.0, 0.0]], dtype=f64))


def test_project_known_answers():
    K = torch.tensor([100.0, 100.0, 50.0, 50.0], dtype=f64)
    xy = torch.tensor([[50.0, 50.0], [70.0, 30.0]], dtype=f64)
    d = torch.tensor([0.25, 0.0], dtype=f64)  # depth 4, and a point at infinity
    P = unproject_patches(xy, d, K)
    # target camera 1 m to the right of the host: T_cw = translation by -1 in x
    T_wc1 = se3_exp(torch.tensor([1.0, 0.0, 0.0, 0, 0, 0], dtype=f64))
    poses = torch.stack([torch.eye(4, dtype=f64), se3_inv(T_wc1)])
    ii, jj, kk = torch.tensor([0, 0, 0]), torch.tensor([0, 1, 1]), torch.tensor([0, 0, 1])
    coords, z, valid = transform_and_project(poses, P, K, ii, jj, kk)
    assert torch.allclose(coords, torch.tensor([[50.0, 50.0], [25.0, 50.0], [70.0, 30.0]], dtype=f64))
    assert torch.allclose(z[:2], torch.tensor([4.0, 4.0], dtype=f64)) and math.isinf(z[2].item())
    assert valid.all()
    # camera moved 5 m forward: the depth-4 point is behind it
    poses[1] = se3_inv(se3_exp(torch.tensor([0.0, 0.0, 5.0, 0, 0, 0], dtype=f64)))
    _, z, valid = transform_and_project(poses, P, K, ii, jj, kk)
    assert z[1].item() == pytest.approx(-1.0) and not valid[1] and valid[2]


def test_relative_poses_both_paths_agree():
    p = make_problem(frames=4, patches=10)
    T = p["poses"]
    ii, jj = p["ii"], p["jj"]
    assert len(ii) >= 16  # takes the all-pairs path
    ref = T[jj] @ torch.linalg.inv(T[ii])
    assert torch.allclose(relative_poses(T, ii, jj), ref, atol=1e-12)
    assert torch.allclose(relative_poses(T, ii[:5], jj[:5]), ref[:5], atol=1e-12)


@pytest.mark.parametrize("per_frame", [False, True])
def test_jacobians_match_finite_differences(per_frame):
    p = make_problem(frames=4, patches=12, per_frame_intrinsics=per_frame)
    T, K, ii, jj, kk = p["poses"], p["K"], p["ii"], p["jj"], p["kk"]
    host = torch.arange(12) % 4
    P = unproject_patches(p["xy"], p["inv_depth"], K, host)
    P[3, 3] = 0.0  # one patch at infinity
    out = transform_and_project(T, P, K, ii, jj, kk, jacobian=True)
    coords, _, valid, J_host, J_target, J_depth = out
    assert valid.all()
    E, eps = len(ii), 1e-6
    fd_host = torch.zeros(E, 2, 6, dtype=f64)
    fd_target = torch.zeros(E, 2, 6, dtype=f64)
    for k in range(6):
        dxi = torch.zeros(6, dtype=f64)
        dxi[k] = eps
        for f in range(4):
            Tp, Tm = T.clone(), T.clone()
            Tp[f] = se3_exp(dxi) @ T[f]
            Tm[f] = se3_exp(-dxi) @ T[f]
            diff = (transform_and_project(Tp, P, K, ii, jj, kk)[0] - transform_and_project(Tm, P, K, ii, jj, kk)[0]) / (2 * eps)
            fd_host[ii == f, :, k] = diff[ii == f]
            fd_target[jj == f, :, k] = diff[jj == f]
    Pp, Pm = P.clone(), P.clone()
    Pp[:, 3] += eps
    Pm[:, 3] -= eps
    fd_depth = (transform_and_project(T, Pp, K, ii, jj, kk)[0] - transform_and_project(T, Pm, K, ii, jj, kk)[0]) / (2 * eps)
    scale = J_target.abs().max().item()
    assert (J_host - fd_host).abs().max().item() < 1e-6 * scale
    assert (J_target - fd_target).abs().max().item() < 1e-6 * scale
    assert (J_depth[..., 0] - fd_depth).abs().max().item() < 1e-6 * J_depth.abs().max().item()
    assert J_host.shape == (E, 2, 6) and J_depth.shape == (E, 2, 1)


# ----------------------------------------------------------------------------------------------
# one step against the dense reference


@pytest.mark.parametrize(
    "case",
    ["one_fixed", "two_fixed", "depth_mask", "per_frame_intrinsics", "noisy_weighted_with_outliers", "large_damping"],
)
def test_one_iteration_equals_dense_reference(case):
    p = make_problem(frames=5, patches=16, per_frame_intrinsics=case == "per_frame_intrinsics")
    N, M, E = 5, 16, len(p["ii"])
    fixed = fixed_mask(N, 2 if case == "two_fixed" else 1)
    kw = {}
    if case == "depth_mask":
        kw["optimize_depth"] = torch.arange(M) % 3 != 0
    if case == "large_damping":
        kw["damping"] = 0.5
    if case == "noisy_weighted_with_outliers":
        g = torch.Generator().manual_seed(9)
        p["target"] = p["target"] + torch.randn(E, 2, generator=g, dtype=f64)
        p["target"][::7] += 300.0
        p["weight"] = 0.1 + torch.rand(E, 2, generator=g, dtype=f64)
    poses, d = perturb(p, fixed)
    T_ba, d_ba = run_ba(p, poses, d, fixed, iterations=1, **kw)
    T_ref, d_ref = dense_step(p, poses, d, fixed, **kw)
    assert (T_ba - T_ref).abs().max().item() < 1e-6
    assert (d_ba - d_ref).abs().max().item() < 1e-6
    assert pose_error(T_ba, poses) > 1e-4  # the step is not trivially zero
    assert torch.equal(T_ba[fixed], poses[fixed])
    if "optimize_depth" in kw:
        assert torch.equal(d_ba[~kw["optimize_depth"]], d[~kw["optimize_depth"]])


# ----------------------------------------------------------------------------------------------
# convergence


def test_converges_to_exact_solution_with_gauge_fixed():
    p = make_problem()
    fixed = fixed_mask(8, 2)  # two fixed poses fix the monocular scale too
    poses, d = perturb(p, fixed)
    assert pose_error(poses, p["poses"]) > 1e-2
    T, d_new = run_ba(p, poses, d, fixed, iterations=10)
    assert pose_error(T, p["poses"]) < 1e-8
    assert (d_new - p["inv_depth"]).abs().max().item() < 1e-8
    res = reprojection_residuals(T, p["xy"], d_new, p["K"], p["ii"], p["jj"], p["kk"], p["target"], p["weight"])
    assert res.item() < 1e-8


def test_converges_up_to_scale_with_one_fixed_pose():
    p = make_problem(seed=3)
    fixed = fixed_mask(8, 1)
    poses, d = perturb(p, fixed, seed=4)
    T, d_new = run_ba(p, poses, d, fixed, iterations=10)
    # pose 0 is the identity, so the solutions are T_cw = [R, s t], d / s
    t_true, t_est = p["poses"][1:, :3, 3], T[1:, :3, 3]
    s = ((t_est * t_true).sum() / (t_true * t_true).sum()).item()
    assert abs(s - 1.0) < 0.2
    assert (T[:, :3, :3] - p["poses"][:, :3, :3]).abs().max().item() < 1e-7
    assert (t_est - s * t_true).abs().max().item() < 1e-7
    assert (d_new * s - p["inv_depth"]).abs().max().item() < 1e-7


def test_noisy_targets_and_gross_outliers():
    """0.5 px noise and 5 % outliers of 200-300 px (> max_residual). Stated accuracy on this geometry
    (0.25 m steps, depths 2..10 m, the two fixed poses set the scale): rotations within 3e-3 rad,
    translations within 3e-2 m, inverse depths (0.1..0.5) within 3e-2; the fit reaches the noise level
    (mean |r| ~ 0.5 * sqrt(2 / pi) = 0.40 px, a little less for the fitted parameters), is a fixed point,
    and is the same as the solve without the outlier edges."""
    p = make_problem(frames=8, patches=60, seed=5)
    E = len(p["ii"])
    g = torch.Generator().manual_seed(6)
    p["target"] = p["target"] + 0.5 * torch.randn(E, 2, generator=g, dtype=f64)
    outlier = torch.rand(E, generator=g, dtype=f64) < 0.05
    assert outlier.sum() > 5
    angle = 2 * math.pi * torch.rand(E, generator=g, dtype=f64)
    mag = 200 + 100 * torch.rand(E, generator=g, dtype=f64)
    p["target"][outlier] += (mag[:, None] * torch.stack([angle.cos(), angle.sin()], -1))[outlier]
    fixed = fixed_mask(8, 2)
    poses, d = perturb(p, fixed, seed=7)
    T, d_new = run_ba(p, poses, d, fixed, iterations=8)
    err = se3_log(T @ se3_inv(p["poses"]))
    assert err[:, 3:].abs().max().item() < 3e-3
    assert err[:, :3].abs().max().item() < 3e-2
    assert (d_new - p["inv_depth"]).abs().max().item() < 3e-2
    res = reprojection_residuals(T, p["xy"], d_new, p["K"], p["ii"], p["jj"], p["kk"], p["target"], p["weight"])
    assert 0.3 < res.item() < 0.42
    T2, d2 = run_ba(p, T, d_new, fixed, iterations=1)
    assert pose_error(T2, T) < 1e-8 and (d2 - d_new).abs().max().item() < 1e-8

    clean = {k: v for k, v in p.items()}
    for k in ("ii", "jj", "kk", "target", "weight"):
        clean[k] = p[k][~outlier]
    T_c, d_c = run_ba(clean, poses, d, fixed, iterations=8)
    assert (T - T_c).abs().max().item() < 1e-10
    assert (d_new - d_c).abs().max().item() < 1e-10


# ----------------------------------------------------------------------------------------------
# masking


def test_masked_edges_change_nothing():
    p = make_problem(frames=6, patches=30, seed=8)
    fixed = fixed_mask(6, 1)
    poses, d = perturb(p, fixed, seed=9)
    T_ref, d_ref = run_ba(p, poses, d, fixed, iterations=3)

    bad = {k: v for k, v in p.items()}
    E = len(p["ii"])
    # a patch 0.5 in front of frame 0, seen from frame 5 (1.25 further forward): behind the camera
    xy = torch.cat([p["xy"], torch.tensor([[320.0, 240.0], [330.0, 250.0]], dtype=f64)])
    inv_depth = torch.cat([d, torch.tensor([2.0, 1.0 / 1.3], dtype=f64)])
    M = p["xy"].shape[0]
    extra_i = torch.tensor([0, 0, 2, 1, 1])
    extra_j = torch.tensor([5, 5, 2, 3, 4])
    extra_k = torch.tensor([M, M + 1, 3, 1, 1])
    # behind (frame 5 is 1.25 ahead of frame 0), too close (1.3 - 1.25 < 0.1), host == target,
    # a huge residual, a non-finite target
    extra_t = torch.tensor([[320.0, 240.0], [330.0, 250.0], [100.0, 100.0], [0.0, 0.0], [float("nan"), 0.0]], dtype=f64)
    coords, z, valid = transform_and_project(
        poses, unproject_patches(xy, inv_depth, p["K"]), p["K"], extra_i, extra_j, extra_k
    )
    assert z[0] < 0 and 0 < z[1] < 0.1 and not valid[:2].any()
    extra_t[3] = coords[3] + torch.tensor([150.0, 0.0], dtype=f64)
    bad.update(
        xy=xy,
        ii=torch.cat([p["ii"], extra_i]), jj=torch.cat([p["jj"], extra_j]), kk=torch.cat([p["kk"], extra_k]),
        target=torch.cat([p["target"], extra_t]), weight=torch.cat([p["weight"], 5 * torch.ones(5, 2, dtype=f64)]),
    )
    T_bad, d_bad = run_ba(bad, poses, inv_depth, fixed, iterations=3)
    assert torch.isfinite(T_bad).all() and torch.isfinite(d_bad).all()
    assert (T_bad - T_ref).abs().max().item() < 1e-12
    assert (d_bad[:M] - d_ref).abs().max().item() < 1e-12
    assert torch.equal(d_bad[M:], inv_depth[M:])  # patches without valid edges keep their depth
    r, w, mask = linearize(poses, xy, inv_depth, p["K"], bad["ii"], bad["jj"], bad["kk"], bad["target"], bad["weight"], jacobian=False)
    assert mask[:E].all() and not mask[E:].any() and torch.equal(w[E:], torch.zeros(5, 2, dtype=f64))


def test_depths_clamped_and_fixed_poses_exact():
    p = make_problem(frames=4, patches=12)
    fixed = torch.tensor([True, False, True, False])
    poses, d = perturb(p, fixed)
    T, d_new = run_ba(p, poses, d, fixed, iterations=2, min_inv_depth=0.15, max_inv_depth=0.3)
    assert torch.equal(T[fixed], poses[fixed])
    assert d_new.min().item() >= 0.15 and d_new.max().item() <= 0.3
    # everything fixed: only depths move; nothing free at all: nothing moves
    T, d_new = run_ba(p, poses, d, torch.ones(4, dtype=torch.bool), iterations=2)
    assert torch.equal(T, poses) and not torch.equal(d_new, d)
    T, d_new = run_ba(p, poses, d, torch.ones(4, dtype=torch.bool), optimize_depth=torch.zeros(12, dtype=torch.bool))
    assert torch.equal(T, poses) and torch.equal(d_new, d)


def test_no_edges():
    p = make_problem(frames=3, patches=6)
    empty = torch.zeros(0, dtype=torch.long)
    T, d = bundle_adjust(p["poses"], p["xy"], p["inv_depth"], p["K"], empty, empty, empty,
                         torch.zeros(0, 2, dtype=f64), torch.zeros(0, 2, dtype=f64), fixed_mask(3, 1))
    assert torch.allclose(T, p["poses"], atol=1e-15) and torch.allclose(d, p["inv_depth"])


def test_solver_fallback_for_indefinite_and_singular_systems():
    S = torch.tensor([[2.0, 0.0], [0.0, -1.0]], dtype=f64)  # Cholesky fails
    x = _solve_spd(S, torch.tensor([2.0, 3.0], dtype=f64))
    assert torch.allclose(x, torch.tensor([1.0, -3.0], dtype=f64))
    S = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=f64)  # singular, consistent: minimum-norm answer
    x = _solve_spd(S, torch.tensor([2.0, 2.0], dtype=f64))
    assert torch.allclose(x, torch.tensor([1.0, 1.0], dtype=f64))


def test_reprojection_residuals_known_value():
    p = make_problem(frames=3, patches=6)
    args = (p["poses"], p["xy"], p["inv_depth"], p["K"], p["ii"], p["jj"], p["kk"])
    assert reprojection_residuals(*args, p["target"]).item() < 1e-9
    shifted = p["target"] + torch.tensor([3.0, -4.0], dtype=f64)
    assert reprojection_residuals(*args, shifted).item() == pytest.approx(3.5)
    w = torch.tensor([[1.0, 0.0]], dtype=f64).expand_as(shifted)
    assert reprojection_residuals(*args, shifted, w).item() == pytest.approx(3.0)


# ----------------------------------------------------------------------------------------------
# differentiability


def test_gradcheck_wrt_target_weight_and_depth():
    p = make_problem(frames=3, patches=4, seed=11)
    fixed = fixed_mask(3, 1)
    poses, d = perturb(p, fixed, seed=12)
    E = len(p["ii"])
    g = torch.Generator().manual_seed(13)
    target = (p["target"] + 0.5 * torch.randn(E, 2, generator=g, dtype=f64)).requires_grad_(True)
    weight = (0.5 + torch.rand(E, 2, generator=g, dtype=f64)).requires_grad_(True)
    d = d.clone().requires_grad_(True)

    def f(target, weight, d):
        return bundle_adjust(poses, p["xy"], d, p["K"], p["ii"], p["jj"], p["kk"], target, weight, fixed, iterations=2)

    assert torch.autograd.gradcheck(f, (target, weight, d))
    poses = poses.clone().requires_grad_(True)
    T, d_new = f(target, weight, d)
    (T[1:, :3, 3].sum() + d_new.sum()).backward()
    for x in (target, weight, d, poses):
        assert torch.isfinite(x.grad).all() and x.grad.abs().max() > 0


def test_gradients_finite_with_masked_edges():
    p = make_problem(frames=4, patches=8, seed=14)
    fixed = fixed_mask(4, 1)
    poses, d = perturb(p, fixed)
    target = p["target"].clone()
    target[0] += 1000.0  # rejected by the residual test
    target = target.requires_grad_(True)
    weight = p["weight"].clone().requires_grad_(True)
    d = torch.cat([d, torch.tensor([1e-4], dtype=f64)]).requires_grad_(True)
    xy = torch.cat([p["xy"], torch.tensor([[320.0, 240.0]], dtype=f64)])
    ii = torch.cat([p["ii"], torch.tensor([0])])
    jj = torch.cat([p["jj"], torch.tensor([1])])
    kk = torch.cat([p["kk"], torch.tensor([8])])
    T, d_new = bundle_adjust(poses, xy, d, p["K"], ii, jj, kk, torch.cat([target, torch.tensor([[0.0, 0.0]], dtype=f64)]),
                             torch.cat([weight, torch.ones(1, 2, dtype=f64)]), fixed)
    (T.sum() + d_new.sum()).backward()
    assert torch.isfinite(target.grad).all() and torch.isfinite(weight.grad).all() and torch.isfinite(d.grad).all()
    assert torch.equal(target.grad[0], torch.zeros(2, dtype=f64))


# ----------------------------------------------------------------------------------------------
# dtypes, devices, timing


def test_float32():
    p = make_problem(dtype=torch.float32)
    fixed = fixed_mask(8, 2)
    poses, d = perturb(p, fixed)
    T, d_new = run_ba(p, poses, d, fixed, iterations=10)
    assert T.dtype == torch.float32 and d_new.dtype == torch.float32
    assert pose_error(T, p["poses"]) < 1e-5
    assert (d_new - p["inv_depth"]).abs().max().item() < 1e-5


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    p = make_problem()
    fixed = fixed_mask(8, 2)
    poses, d = perturb(p, fixed)
    T, d_new = run_ba(p, poses, d, fixed, iterations=3)
    pc = {k: v.cuda() for k, v in p.items()}
    Tc, dc = run_ba(pc, poses.cuda(), d.cuda(), fixed.cuda(), iterations=3)
    assert Tc.device.type == "cuda"
    assert torch.allclose(Tc.cpu(), T, atol=1e-9) and torch.allclose(dc.cpu(), d_new, atol=1e-9)


def test_timing_dpvo_sized_window():
    """Not an assertion on speed: prints the time of 2 iterations for 10 frames, 1000 patches,
    10000 edges (run pytest with -s to see it)."""
    g = torch.Generator().manual_seed(0)
    N, M, E = 10, 1000, 10000
    xi = torch.zeros(N, 6)
    xi[:, 2] = 0.1 * torch.arange(N)
    poses = se3_inv(se3_exp(xi))
    K = torch.tensor(INTRINSICS)
    kk = torch.arange(E) % M
    ii = (torch.arange(M) % N)[kk]
    jj = (ii + 1 + torch.randint(0, N - 1, (E,), generator=g)) % N
    xy = torch.rand(M, 2, generator=g) * torch.tensor([WIDTH, HEIGHT])
    d = 0.2 + 0.3 * torch.rand(M, generator=g)
    P = unproject_patches(xy, d, K)
    target = transform_and_project(poses, P, K, ii, jj, kk)[0] + torch.randn(E, 2, generator=g)
    weight = torch.rand(E, 2, generator=g)
    fixed = fixed_mask(N, 1)
    for dtype, threads in ((torch.float32, 1), (torch.float64, 1), (torch.float32, 2)):
        torch.set_num_threads(threads)
        args = [x.to(dtype) if x.is_floating_point() else x for x in (poses, xy, d, K, ii, jj, kk, target, weight)]
        bundle_adjust(*args, fixed)  # warm-up
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            T, d_new = bundle_adjust(*args, fixed, iterations=2)
            times.append(time.perf_counter() - t0)
        assert torch.isfinite(T).all()
        print(f"\nbundle_adjust {N} frames, {M} patches, {E} edges, 2 iterations, {dtype}, {threads} thread(s): "
              f"min {1e3 * min(times):.1f} ms, median {1e3 * sorted(times)[2]:.1f} ms")
    torch.set_num_threads(1)
