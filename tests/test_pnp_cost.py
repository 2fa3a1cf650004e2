"""Camera, cost and pose-vector tests: analytic Jacobians against autograd and finite differences
(float64), the half-Huber cost, chunked evaluation, and the quaternion conventions."""

from __future__ import annotations

import math

import numpy as np
import torch

from eprogdr.geometry import so3_exp
from eprogdr.pnp.camera import project_with_jacobian
from eprogdr.pnp.cost import (
    evaluate_cost,
    half_huber,
    huber_delta,
    linearize,
    normal_equations,
    planar_problem,
    residuals_and_jacobian,
)
from eprogdr.pnp.pose_vector import (
    apply_increment,
    matrix_to_yvec,
    quaternion_increment_matrix,
    yvec_to_matrix,
)
from eprogdr.pnp.synthetic import make_problems

F64 = torch.float64


def _problem(B=3, N=40, seed=0, skew=0.0):
    p = make_problems(B, N, seed=seed)
    K = p.K.clone()
    K[:, 0, 1] = skew
    return p, K, matrix_to_yvec(p.T_cam_obj)


def test_pose_vector_round_trip_and_scalar_first():
    p, _, y = _problem(B=8)
    assert torch.allclose(yvec_to_matrix(y), p.T_cam_obj, atol=1e-12)
    assert bool((y[:, 3] >= 0).all())
    # Scalar first: q = (cos θ/2, sin θ/2 · x̂) is a rotation by θ about x.
    th = 0.7
    y1 = torch.tensor([[0.1, 0.2, 0.3, math.cos(th / 2), math.sin(th / 2), 0.0, 0.0]], dtype=F64)
    R = yvec_to_matrix(y1)[0, :3, :3]
    expected = torch.tensor(so3_exp(np.array([th, 0.0, 0.0])), dtype=F64)
    assert torch.allclose(R, expected, atol=1e-12)


def test_increment_is_a_left_camera_frame_rotation():
    """q ⊕ δθ = normalize((1, −δθ) ⊗ q): exactly a rotation by 2·atan|δθ| about −δθ̂, on the left."""
    _, _, y = _problem(B=4)
    g = torch.Generator().manual_seed(1)
    d = torch.randn(4, 6, generator=g, dtype=F64) * 0.3
    y_new = apply_increment(y, d)
    T, T_new = yvec_to_matrix(y), yvec_to_matrix(y_new)
    assert torch.allclose(T_new[:, :3, 3], T[:, :3, 3] + d[:, :3], atol=1e-12)
    for b in range(4):
        th = d[b, 3:].numpy()
        angle = 2 * math.atan(np.linalg.norm(th))
        R_left = so3_exp(-angle * th / np.linalg.norm(th))
        assert np.allclose(T_new[b, :3, :3].numpy(), R_left @ T[b, :3, :3].numpy(), atol=1e-12)
    # T(q)ᵀ q = 0: the increment is tangent to S³.
    Tq = quaternion_increment_matrix(y[:, 3:])
    assert torch.allclose(Tq.mT @ y[:, 3:, None], torch.zeros(4, 3, 1, dtype=F64))


def _plain_residual(y, x3d, x2d, w2d, K, bounds=None):
    """w ∘ (π(y) − x) without the Huber rescaling (δ huge)."""
    big = torch.full((y.shape[0],), 1e12, dtype=F64)
    return linearize(y, x3d, x2d, w2d, K, delta=big, bounds=bounds).residual


def test_jacobian_matches_autograd():
    p, K, y = _problem(B=3, N=30, skew=1.5)
    y = apply_increment(y, torch.full((3, 6), 0.02, dtype=F64))  # away from the optimum
    big = torch.full((3,), 1e12, dtype=F64)
    _, J = residuals_and_jacobian(y, p.x3d, p.x2d, p.w2d, K, delta=big)
    for b in range(3):

        def f(d, b=b):
            return _plain_residual(
                apply_increment(y[b : b + 1], d[None]),
                p.x3d[b : b + 1],
                p.x2d[b : b + 1],
                p.w2d[b : b + 1],
                K[b : b + 1],
            )[0]

        J_auto = torch.autograd.functional.jacobian(f, torch.zeros(6, dtype=F64))
        assert torch.allclose(J[b], J_auto, rtol=1e-9, atol=1e-9 * J_auto.abs().max())


def test_projection_jacobian_matches_central_differences():
    p, K, y = _problem(B=2, N=20, skew=-2.0)
    uv, J = project_with_jacobian(y, p.x3d, K)
    h = 1e-6
    for k in range(6):
        e = torch.zeros(2, 6, dtype=F64)
        e[:, k] = h
        up, _ = project_with_jacobian(apply_increment(y, e), p.x3d, K)
        um, _ = project_with_jacobian(apply_increment(y, -e), p.x3d, K)
        fd = (up - um) / (2 * h)
        assert torch.allclose(J[..., k], fd, rtol=1e-6, atol=1e-5)


def test_robust_gradient_is_exact_gradient_of_the_cost():
    """g = J̃ᵀ r̃ equals ∇_δ f exactly, with the Huber tail active on some points."""
    p, K, y = _problem(B=2, N=50)
    x2d = p.x2d.clone()
    x2d[:, :10] += 40.0  # outliers beyond δ
    delta = huber_delta(p.w2d, x2d)
    y = apply_increment(y, torch.full((2, 6), 0.01, dtype=F64))
    cost, H, g = normal_equations(y, planar_problem(p.x3d, x2d, p.w2d, K, delta=delta))
    d = torch.zeros(2, 6, dtype=F64, requires_grad=True)
    f = evaluate_cost(apply_increment(y, d), p.x3d, x2d, p.w2d, K, delta=delta)
    assert torch.allclose(f, cost, rtol=1e-12)
    (grad,) = torch.autograd.grad(f.sum(), d)
    assert torch.allclose(grad, g, rtol=1e-8, atol=1e-8)
    s = (linearize(y, p.x3d, x2d, p.w2d, K, delta=delta * 1e12).residual.view(2, -1, 2)).norm(dim=-1)
    assert bool((s > delta[:, None]).any()), "the test must exercise the Huber tail"
    assert torch.allclose(H, H.mT) and bool((torch.linalg.eigvalsh(H) > 0).all())


def test_clipped_rows_are_zero_and_others_exact():
    p, K, y = _problem(B=1, N=30)
    uv, _ = project_with_jacobian(y, p.x3d, K)
    mid = uv[0].median(dim=0).values
    bounds = (torch.full((1, 2), -1e9, dtype=F64), mid[None].clone())  # clamps about half the coords
    uv_b, J_b = project_with_jacobian(y, p.x3d, K, bounds=bounds)
    _, J = project_with_jacobian(y, p.x3d, K)
    clipped = uv[0] > mid
    assert bool(clipped.any()) and bool((~clipped).any())
    assert torch.equal(uv_b[0][clipped], mid.expand_as(uv[0])[clipped])
    assert bool((J_b[0][clipped] == 0).all())
    assert torch.allclose(J_b[0][~clipped], J[0][~clipped])
    # Points behind z_min: z-clipped, both rows zero; unclipped without clip_jac.
    y_far = y.clone()
    y_far[:, 2] = -1.0
    _, J_z = project_with_jacobian(y_far, p.x3d, K)
    assert bool((J_z == 0).all())
    _, J_nc = project_with_jacobian(y_far, p.x3d, K, clip_jac=False)
    assert bool((J_nc != 0).any())


def test_half_huber_values_and_gradient_at_zero():
    delta = torch.tensor(2.0, dtype=F64)
    s = torch.tensor([0.0, 1.0, 2.0, 3.0, 10.0], dtype=F64, requires_grad=True)
    rho = half_huber(s**2, delta)
    expected = torch.where(s <= delta, 0.5 * s**2, delta * s - 0.5 * delta**2)
    assert torch.allclose(rho, expected)
    (g,) = torch.autograd.grad(rho.sum(), s)
    assert bool(torch.isfinite(g).all())
    assert torch.allclose(g, torch.clamp(s, max=2.0).detach())


def test_huber_delta_formula():
    p, _, _ = _problem(B=2, N=30)
    d = huber_delta(p.w2d, p.x2d)
    for b in range(2):
        expected = 0.1 * p.w2d[b].mean() * math.sqrt(float(p.x2d[b].var(dim=0).sum()))
        assert math.isclose(float(d[b]), float(expected), rel_tol=1e-12)


def test_evaluate_cost_many_samples_chunked_and_differentiable():
    p, K, y = _problem(B=3, N=25)
    g = torch.Generator().manual_seed(3)
    samples = apply_increment(y.expand(4, 5, 3, 7), 0.05 * torch.randn(4, 5, 3, 6, generator=g, dtype=F64))
    delta = huber_delta(p.w2d, p.x2d)
    full = evaluate_cost(samples, p.x3d, p.x2d, p.w2d, K, delta=delta)
    assert full.shape == (4, 5, 3)
    flat = samples.reshape(-1, 3, 7)
    per = torch.stack([linearize(s, p.x3d, p.x2d, p.w2d, K, delta=delta).cost for s in flat])
    assert torch.allclose(full.reshape(-1, 3), per, rtol=1e-12)
    grads = []
    for chunk in (1 << 30, 100):  # one chunk, then checkpointed chunks of one sample
        x3d, x2d, w2d = (a.clone().requires_grad_(True) for a in (p.x3d, p.x2d, p.w2d))
        c = evaluate_cost(samples, x3d, x2d, w2d, K, delta=huber_delta(w2d, x2d), points_per_chunk=chunk)
        assert torch.allclose(c, full, rtol=1e-12)
        grads.append(torch.autograd.grad(c.sum(), (x3d, x2d, w2d)))
    for a, b in zip(*grads, strict=True):
        assert bool(torch.isfinite(a).all()) and bool((a != 0).any())
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)


def test_hot_path_quaternion_formulas_match_roma():
    import roma

    from eprogdr.pnp.pose_vector import quaternion_to_rotation, wxyz_to_xyzw

    g = torch.Generator().manual_seed(7)
    q = torch.randn(50, 4, generator=g, dtype=F64)
    q_unit = q / q.norm(dim=-1, keepdim=True)
    expected = roma.unitquat_to_rotmat(wxyz_to_xyzw(q_unit))
    assert torch.allclose(quaternion_to_rotation(q), expected, atol=1e-12)
    # apply_increment's rotation equals normalize((1, −δθ) ⊗ q) computed with roma's product.
    d = 0.2 * torch.randn(50, 6, generator=g, dtype=F64)
    y = torch.cat([torch.zeros(50, 3, dtype=F64), q_unit], dim=-1)
    left = torch.cat([torch.ones(50, 1, dtype=F64), -d[:, 3:]], dim=-1)
    prod = roma.quat_product(wxyz_to_xyzw(left), wxyz_to_xyzw(q_unit))
    prod = prod / prod.norm(dim=-1, keepdim=True)
    got = wxyz_to_xyzw(apply_increment(y, d)[:, 3:])
    assert torch.allclose(got, prod, atol=1e-12)
