"""Batched Levenberg-Marquardt (Ceres-style trust region as in EPro-PnP (Chen et al., CVPR 2022)) and
Gauss-Newton fast mode for
the half-Huber PnP cost, with the Laplace covariance at the solution and one differentiable
Gauss-Newton step for the derivative regulariser (EPro-PnP v2).

Hand-written rather than a library solver because it must run as one batched torch computation over
B RoIs (no per-RoI loop), follow the reference's fixed-iteration trust-region schedule exactly, and
keep the last step differentiable w.r.t. the correspondences.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from eprogdr.pnp.camera import Bounds
from eprogdr.pnp.cost import PlanarProblem, huber_delta, normal_equations, planar_problem
from eprogdr.pnp.pose_vector import apply_increment


@dataclass(frozen=True)
class LMOptions:
    """Solver settings; defaults are EPro-PnP's (Chen et al., CVPR 2022, and its released code).

    ``fast_mode`` is plain Gauss-Newton: H + eps·I, every step accepted, no Jacobian clipping.
    ``compute_gn_step`` also returns the differentiable one-step ``y_plus`` (costs one more
    linearisation with autograd on).
    """

    num_iter: int = 10
    fast_mode: bool = False
    min_lm_diagonal: float = 1e-6
    max_lm_diagonal: float = 1e32
    min_relative_decrease: float = 1e-3
    initial_trust_region_radius: float = 30.0
    max_trust_region_radius: float = 1e16
    eps: float = 1e-5
    z_min: float = 0.01
    relative_delta: float = 0.1
    compute_gn_step: bool = True


@dataclass(frozen=True)
class LMResult:
    """y (B, 7) detached solution; cost (B,) = f(y); cov_internal (B, 6, 6) = (JᵀJ + eps·I)⁻¹ over
    the solver's local increment [δt, δθ] (see ``pose_vector``); y_plus (B, 7) one differentiable GN
    step from y.detach(), or None when not requested; valid (B,) False where the solve produced a
    non-finite pose/cost or a singular normal matrix (such rows hold finite but meaningless values).
    """

    y: torch.Tensor
    cost: torch.Tensor
    cov_internal: torch.Tensor
    y_plus: torch.Tensor | None
    valid: torch.Tensor


def _solve_spd(A: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A (B, 6, 6) SPD, b (B, 6) -> (A⁻¹ b, ok (B,)); rows whose Cholesky fails get a zero step."""
    L, info = torch.linalg.cholesky_ex(A)
    ok = info == 0
    L = torch.where(ok[:, None, None], L, torch.eye(6, dtype=A.dtype, device=A.device))
    x = torch.cholesky_solve(b[..., None], L)[..., 0]
    ok = ok & torch.isfinite(x).all(dim=-1)
    return torch.where(ok[:, None], x, torch.zeros_like(x)), ok


def _eye_eps(H: torch.Tensor, eps: float) -> torch.Tensor:
    return H + eps * torch.eye(6, dtype=H.dtype, device=H.device)


def levenberg_marquardt(
    y0: torch.Tensor,
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    options: LMOptions = LMOptions(),
    *,
    delta: torch.Tensor | None = None,
    bounds: Bounds | None = None,
) -> LMResult:
    """Minimise f(y) from y0 for every RoI at once.

    y0: (B, 7) = [t, q_wxyz]; x3d (B, N, 3) m; x2d (B, N, 2) px; w2d (B, N, 2); K (B, 3, 3);
    delta (B,) Huber threshold (default ``huber_delta(w2d, x2d, options.relative_delta)``);
    bounds ``(lb, ub)`` each (B, 2) or None. Computation follows the dtype/device of the inputs.
    Inputs are not validated here (see ``validation``); ``solve.solve_pnp`` is the checked entry.
    """
    if delta is None:
        delta = huber_delta(w2d, x2d, options.relative_delta)
    with torch.no_grad():
        prob = planar_problem(
            x3d.detach(), x2d.detach(), w2d.detach(), K.detach(), delta=delta.detach(),
            bounds=_detach_bounds(bounds), z_min=options.z_min,
        )
        y = y0.detach()
        if options.fast_mode:
            for _ in range(options.num_iter):
                _, H, g = normal_equations(y, prob, clip_jac=False)
                step, _ = _solve_spd(_eye_eps(H, options.eps), -g)
                y = apply_increment(y, step)
            cost, H, _ = normal_equations(y, prob, clip_jac=False)
        else:
            y, H, cost = _trust_region(y, prob, options)
        cov, cov_ok = _covariance(H, options.eps)
        valid = cov_ok & torch.isfinite(cost) & torch.isfinite(y).all(dim=-1)
    y_plus = None
    if options.compute_gn_step:
        y_plus = gauss_newton_step(y, x3d, x2d, w2d, K, delta=delta, bounds=bounds, options=options)
    return LMResult(y=y, cost=cost, cov_internal=cov, y_plus=y_plus, valid=valid)


def gauss_newton(
    y0: torch.Tensor,
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    options: LMOptions = LMOptions(num_iter=3),
    *,
    delta: torch.Tensor | None = None,
    bounds: Bounds | None = None,
) -> LMResult:
    """Fast mode: ``levenberg_marquardt`` with ``fast_mode=True`` (plain Gauss-Newton)."""
    options = dataclasses.replace(options, fast_mode=True)
    return levenberg_marquardt(y0, x3d, x2d, w2d, K, options, delta=delta, bounds=bounds)


def gauss_newton_step(
    y: torch.Tensor,
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    *,
    delta: torch.Tensor,
    bounds: Bounds | None = None,
    options: LMOptions = LMOptions(),
) -> torch.Tensor:
    """One differentiable GN step y⁺ = y.detach() ⊕ (−(JᵀJ + eps·I)⁻¹ Jᵀr): (B, 7).

    Gradients flow through J and r into x3d, x2d, w2d (and delta), not into y.
    """
    y = y.detach()
    prob = planar_problem(x3d, x2d, w2d, K, delta=delta, bounds=bounds, z_min=options.z_min)
    _, H, g = normal_equations(y, prob, clip_jac=not options.fast_mode)
    A = _eye_eps(H, options.eps)
    L, info = torch.linalg.cholesky_ex(A.detach())
    ok = (info == 0)[:, None]
    # Solve with a differentiable linear solve where A is SPD; elsewhere take no step (no NaN).
    safe_A = torch.where(ok[..., None], A, torch.eye(6, dtype=A.dtype, device=A.device))
    step = -torch.linalg.solve(safe_A, g)
    step = torch.where(ok & torch.isfinite(step), step, torch.zeros_like(step))
    return apply_increment(y, step)


def _trust_region(
    y: torch.Tensor, prob: PlanarProblem, o: LMOptions
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Ceres-style LM with per-RoI radius; returns (y, H at y, f(y))."""
    cost, H, g = normal_equations(y, prob)
    B = y.shape[0]
    radius = torch.full((B,), o.initial_trust_region_radius, dtype=y.dtype, device=y.device)
    decrease_factor = torch.full_like(radius, 2.0)
    for _ in range(o.num_iter):
        diag = H.diagonal(dim1=-2, dim2=-1).clamp(o.min_lm_diagonal, o.max_lm_diagonal)
        H_lm = H + torch.diag_embed(diag / radius[:, None] + o.eps)
        step, ok = _solve_spd(H_lm, -g)
        y_new = apply_increment(y, step)
        cost_new, H_new, g_new = normal_equations(y_new, prob)
        model_decrease = -(step * ((H @ step[..., None])[..., 0] * 0.5 + g)).sum(dim=-1)
        ratio = (cost - cost_new) / model_decrease
        accept = ok & (ratio >= o.min_relative_decrease) & (model_decrease > 0) & torch.isfinite(cost_new)
        grown = radius / torch.clamp(1.0 - (2.0 * ratio - 1.0) ** 3, min=1.0 / 3.0)
        radius = torch.where(
            accept, grown.clamp(o.eps, o.max_trust_region_radius), radius / decrease_factor
        )
        decrease_factor = torch.where(accept, torch.full_like(decrease_factor, 2.0), decrease_factor * 2.0)
        y = torch.where(accept[:, None], y_new, y)
        H = torch.where(accept[:, None, None], H_new, H)
        g = torch.where(accept[:, None], g_new, g)
        cost = torch.where(accept, cost_new, cost)
    return y, H, cost


def _covariance(H: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(H + eps·I)⁻¹ (B, 6, 6) and ok (B,); failed rows get the identity (flagged invalid)."""
    A = _eye_eps(H, eps)
    L, info = torch.linalg.cholesky_ex(A)
    ok = (info == 0) & torch.isfinite(A).all(dim=(-2, -1))
    eye = torch.eye(6, dtype=H.dtype, device=H.device)
    cov = torch.cholesky_inverse(torch.where(ok[:, None, None], L, eye))
    ok = ok & torch.isfinite(cov).all(dim=(-2, -1))
    return torch.where(ok[:, None, None], cov, eye.expand_as(cov)), ok


def _detach_bounds(bounds: Bounds | None) -> Bounds | None:
    return None if bounds is None else (bounds[0].detach(), bounds[1].detach())
