"""SO(3) / SE(3) helpers of the frontend against known answers."""

import math

import numpy as np
import pytest
import torch

from dinovo_slam.frontend.lie import (
    interpolate_pose,
    pose_inv_np,
    se3_adjoint,
    se3_exp,
    se3_inv,
    se3_log,
    skew,
    so3_exp,
    so3_log,
    vee,
)

f64 = torch.float64


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny tensors: intra-op threads only add overhead, and stall when the cores are shared."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _rot_z(theta: float, dtype=f64) -> torch.Tensor:
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)


def _twist_matrix(xi: torch.Tensor) -> torch.Tensor:
    M = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype)
    M[..., :3, :3] = skew(xi[..., 3:])
    M[..., :3, 3] = xi[..., :3]
    return M


def _axes(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(n, 3, generator=g, dtype=f64)
    return a / a.norm(dim=-1, keepdim=True)


def test_skew_is_cross_product_and_vee_inverts_it():
    a, b = torch.tensor([1.0, -2.0, 0.5], dtype=f64), torch.tensor([0.3, 0.7, -1.1], dtype=f64)
    assert torch.allclose(skew(a) @ b, torch.linalg.cross(a, b))
    assert torch.allclose(vee(skew(a)), a)
    assert skew(torch.zeros(5, 2, 3)).shape == (5, 2, 3, 3)


def test_so3_exp_rotation_about_z_by_known_angle():
    for theta in (0.3, math.pi / 2, 2.0, math.pi):
        R = so3_exp(torch.tensor([0.0, 0.0, theta], dtype=f64))
        assert torch.allclose(R, _rot_z(theta), atol=1e-15)
    R = so3_exp(torch.tensor([0.0, 0.0, math.pi / 2], dtype=f64))
    assert torch.allclose(R @ torch.tensor([1.0, 0.0, 0.0], dtype=f64), torch.tensor([0.0, 1.0, 0.0], dtype=f64))


def test_so3_log_rotation_about_z_by_known_angle():
    for theta in (1e-9, 0.3, math.pi / 2, 3.0, math.pi - 1e-7):
        assert torch.allclose(so3_log(_rot_z(theta)), torch.tensor([0.0, 0.0, theta], dtype=f64), atol=1e-12)
    w = so3_log(_rot_z(math.pi))  # exactly pi: either axis sign is right
    assert torch.allclose(w.abs(), torch.tensor([0.0, 0.0, math.pi], dtype=f64), atol=1e-12)


def test_se3_exp_of_pure_translation():
    v = torch.tensor([1.5, -2.0, 0.25], dtype=f64)
    T = se3_exp(torch.cat([v, torch.zeros(3, dtype=f64)]))
    expected = torch.eye(4, dtype=f64)
    expected[:3, 3] = v
    assert torch.equal(T, expected)


def test_se3_exp_screw_about_z_known_answer():
    # w = (pi/2) e_z, v = e_x: t = V v with V's first column [sin t / t, (1 - cos t) / t, 0] = [2/pi, 2/pi, 0]
    xi = torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2], dtype=f64)
    T = se3_exp(xi)
    assert torch.allclose(T[:3, :3], _rot_z(math.pi / 2), atol=1e-15)
    assert torch.allclose(T[:3, 3], torch.tensor([2 / math.pi, 2 / math.pi, 0.0], dtype=f64), atol=1e-15)
    assert torch.equal(T[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=f64))


def test_exp_matches_matrix_exponential():
    g = torch.Generator().manual_seed(1)
    xi = torch.randn(64, 6, generator=g, dtype=f64)
    xi[:8] *= 1e-6  # small-angle branch
    assert torch.allclose(se3_exp(xi), torch.linalg.matrix_exp(_twist_matrix(xi)), atol=1e-12)
    assert torch.allclose(so3_exp(xi[:, 3:]), torch.linalg.matrix_exp(skew(xi[:, 3:])), atol=1e-12)


@pytest.mark.parametrize(
    "angles",
    [
        torch.logspace(-12, -2, 50, dtype=f64),  # near zero
        torch.linspace(0.1, 3.0, 50, dtype=f64),  # generic
        math.pi - torch.logspace(-10, -1, 50, dtype=f64),  # near pi
    ],
)
def test_exp_log_round_trips(angles):
    w = _axes(angles.shape[0]) * angles[:, None]
    assert torch.allclose(so3_log(so3_exp(w)), w, atol=1e-12, rtol=0)
    g = torch.Generator().manual_seed(2)
    xi = torch.cat([torch.randn(angles.shape[0], 3, generator=g, dtype=f64), w], dim=-1)
    assert torch.allclose(se3_log(se3_exp(xi)), xi, atol=1e-9, rtol=0)
    T = se3_exp(xi)
    assert torch.allclose(se3_exp(se3_log(T)), T, atol=1e-12, rtol=0)


def test_log_at_exactly_pi_round_trips():
    for axis in torch.eye(3, dtype=f64).unbind(0):
        R = so3_exp(math.pi * axis)
        w = so3_log(R)
        assert abs(w.norm().item() - math.pi) < 1e-12
        assert torch.allclose(so3_exp(w), R, atol=1e-12)
    R = so3_exp(math.pi * _axes(16, seed=5))
    assert torch.allclose(so3_exp(so3_log(R)), R, atol=1e-12)


def test_identity_and_zero():
    assert torch.equal(se3_exp(torch.zeros(6, dtype=f64)), torch.eye(4, dtype=f64))
    assert torch.equal(se3_log(torch.eye(4, dtype=f64)), torch.zeros(6, dtype=f64))
    assert torch.equal(so3_log(torch.eye(3, dtype=f64)), torch.zeros(3, dtype=f64))


def test_gradients_finite_at_zero_and_equal_to_generators():
    xi = torch.zeros(6, dtype=f64, requires_grad=True)
    J = torch.autograd.functional.jacobian(se3_exp, xi)  # (4, 4, 6)
    assert torch.isfinite(J).all()
    # d exp / d xi at 0 is the generator: translation columns -> e_k in the last column, rotation -> skew(e_k)
    for k in range(3):
        G = torch.zeros(4, 4, dtype=f64)
        G[k, 3] = 1.0
        assert torch.equal(J[..., k], G)
        G = torch.zeros(4, 4, dtype=f64)
        G[:3, :3] = skew(torch.eye(3, dtype=f64)[k])
        assert torch.equal(J[..., 3 + k], G)
    # and the log's derivative at the identity is its inverse
    Jl = torch.autograd.functional.jacobian(lambda x: se3_log(se3_exp(x)), xi)
    assert torch.allclose(Jl, torch.eye(6, dtype=f64), atol=1e-12)
    for f in (so3_log, se3_log):
        x = torch.eye(3 if f is so3_log else 4, dtype=f64, requires_grad=True)
        f(x).sum().backward()
        assert torch.isfinite(x.grad).all()


def test_gradients_finite_at_pi():
    R = so3_exp(torch.tensor([0.0, 0.0, math.pi], dtype=f64)).requires_grad_(True)
    so3_log(R).sum().backward()
    assert torch.isfinite(R.grad).all()
    w = torch.tensor([0.0, 0.0, math.pi], dtype=f64, requires_grad=True)
    se3_exp(torch.cat([torch.ones(3, dtype=f64), w])).sum().backward()
    assert torch.isfinite(w.grad).all()


@pytest.mark.parametrize("angle", [1e-7, 1e-3, 0.5, 2.0, 2.9, math.pi - 1e-4])
def test_gradcheck(angle):
    g = torch.Generator().manual_seed(3)
    w = _axes(2, seed=4) * angle
    xi = torch.cat([torch.randn(2, 3, generator=g, dtype=f64), w], -1).requires_grad_(True)
    assert torch.autograd.gradcheck(se3_exp, (xi,))
    T = se3_exp(xi.detach()).requires_grad_(True)
    assert torch.autograd.gradcheck(se3_log, (T,))
    assert torch.autograd.gradcheck(so3_log, (T[..., :3, :3].detach().clone().requires_grad_(True),))


def test_inverse_and_adjoint():
    g = torch.Generator().manual_seed(6)
    T = se3_exp(torch.randn(10, 6, generator=g, dtype=f64))
    assert torch.allclose(T @ se3_inv(T), torch.eye(4, dtype=f64).expand(10, 4, 4), atol=1e-12)
    assert torch.allclose(se3_inv(T), torch.linalg.inv(T), atol=1e-12)
    xi = torch.randn(10, 6, generator=g, dtype=f64)
    lhs = T @ se3_exp(xi) @ se3_inv(T)
    rhs = se3_exp((se3_adjoint(T) @ xi[..., None])[..., 0])
    assert torch.allclose(lhs, rhs, atol=1e-12)
    Tn = T.numpy()
    assert np.allclose(pose_inv_np(Tn), np.linalg.inv(Tn), atol=1e-12)
    assert np.allclose(pose_inv_np(Tn[0]) @ Tn[0], np.eye(4), atol=1e-12)


def test_interpolate_pose():
    T0 = torch.eye(4, dtype=f64)
    T1 = se3_exp(torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 1.2], dtype=f64))
    mid = interpolate_pose(T0, T1, 0.5)
    assert torch.allclose(mid[:3, :3], _rot_z(0.6), atol=1e-15)
    # pure translation interpolates linearly
    Ta = se3_exp(torch.tensor([1.0, 2.0, 3.0, 0.0, 0.0, 0.0], dtype=f64))
    Tb = se3_exp(torch.tensor([3.0, 2.0, -1.0, 0.0, 0.0, 0.0], dtype=f64))
    assert torch.allclose(interpolate_pose(Ta, Tb, 0.25)[:3, 3], torch.tensor([1.5, 2.0, 2.0], dtype=f64))
    # end points, batched alpha, and the same curve for T_wc and T_cw
    g = torch.Generator().manual_seed(7)
    A, B = se3_exp(torch.randn(5, 6, generator=g, dtype=f64)), se3_exp(torch.randn(5, 6, generator=g, dtype=f64))
    assert torch.allclose(interpolate_pose(A, B, 0.0), A, atol=1e-12)
    assert torch.allclose(interpolate_pose(A, B, 1.0), B, atol=1e-12)
    alpha = torch.linspace(0, 1, 5, dtype=f64)
    C = interpolate_pose(A, B, alpha)
    assert torch.allclose(se3_inv(C), interpolate_pose(se3_inv(A), se3_inv(B), alpha), atol=1e-12)
    # geodesic: equal steps along the curve
    half = interpolate_pose(A, B, 0.5)
    assert torch.allclose(se3_log(se3_inv(A) @ half), se3_log(se3_inv(half) @ B), atol=1e-12)


def test_float32_and_dtype_preserved():
    g = torch.Generator().manual_seed(8)
    xi = torch.randn(100, 6, generator=g)
    xi[:, 3:] *= 3.0 / xi[:, 3:].norm(dim=-1, keepdim=True).clamp_min(3.0)  # angles below pi
    xi[:10] *= 1e-4
    T = se3_exp(xi)
    assert T.dtype == torch.float32
    assert torch.allclose(se3_log(T), xi, atol=2e-5)
    w = _axes(10).float() * (math.pi - 1e-3)
    assert torch.allclose(so3_exp(so3_log(so3_exp(w))), so3_exp(w), atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda():
    xi = torch.randn(10, 6, device="cuda")
    T = se3_exp(xi)
    assert T.device.type == "cuda"
    assert torch.allclose(se3_log(T), xi, atol=1e-4)
