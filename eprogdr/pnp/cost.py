"""EPro-PnP's adaptive half-Huber reprojection cost (EPro-PnP (Chen et al., CVPR 2022); ``docs/pnp.md``),
its IRLS-weighted residuals
and Jacobians for the solver, and a chunked evaluator for many candidate poses at once (AMIS).

    r_i = w_i ∘ (π(y; X_i) − x_i),   s_i = ‖r_i‖,   f(y) = Σ_i ρ_δ(s_i),
    ρ_δ(s) = ½ s²  (s ≤ δ),   δ s − ½ δ²  (s > δ),   δ = 0.1 · mean(w) · sqrt(Var(x_x) + Var(x_y)).

For Gauss-Newton/LM the residuals and Jacobian rows are rescaled Ceres-style by sqrt(ρ′(s)/s) =
sqrt(min(1, δ/s)), so ½‖r̃‖² = f for inliers and JᵀJ is the usual robust approximation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.utils.checkpoint import checkpoint

from eprogdr.pnp.camera import Bounds, planar_jacobian, project_planar
from eprogdr.pnp.pose_vector import quaternion_to_rotation
from eprogdr.pnp.sample_cost import sample_cost

DEFAULT_POINTS_PER_CHUNK = 1 << 21
"""Candidate-pose × RoI × point triples per chunk of ``evaluate_cost`` (about 100 MB of fp32
temporaries); bounds memory for K=512 × B=64 × N=4096 regardless of the number of samples."""


def huber_delta(w2d: torch.Tensor, x2d: torch.Tensor, relative_delta: float = 0.1) -> torch.Tensor:
    """Adaptive Huber threshold per RoI. w2d, x2d: (B, N, 2) -> δ (B,).

    Differentiable w.r.t. ``w2d`` and ``x2d`` (EPro-PnP 6DoF does not detach ``w2d`` here). The
    variance is torch's default (unbiased), as in the reference.
    """
    return w2d.mean(dim=(-2, -1)) * x2d.var(dim=-2).sum(dim=-1).sqrt() * relative_delta


def half_huber(s_sq: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """ρ_δ as a function of s²: ½ s² − ½ relu(s − δ)² (equal to the two-branch form).

    s_sq: (...), delta broadcastable to it -> (...). The clamp keeps the sqrt's gradient finite at
    s = 0 (where the relu branch is inactive and contributes exactly zero).
    """
    excess = torch.relu(s_sq.clamp(min=1e-30).sqrt() - delta)
    return 0.5 * (s_sq - excess * excess)


def robust_scale(s_sq: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Ceres-style residual rescaling sqrt(ρ′(s)/s) = sqrt(min(1, δ/s)): s_sq (...) -> (...)."""
    return (delta * s_sq.clamp(min=1e-30).rsqrt()).clamp(max=1.0).sqrt()


def _cost_chunk(
    y: torch.Tensor,
    X: torch.Tensor,
    x: torch.Tensor,
    w: torch.Tensor,
    K: torch.Tensor,
    delta: torch.Tensor,
    lb: torch.Tensor | None,
    ub: torch.Tensor | None,
    z_min: float,
) -> torch.Tensor:
    """y: (S, B, 7), planar X (B, 3, N), x, w (B, 2, N) -> cost (S, B).

    One batched matmul projects all S poses of a RoI at once (the S camera matrices K R stacked as
    rows), so the points are never copied S times and every later op runs on contiguous N-rows.
    """
    S, B = y.shape[:2]
    P = K @ quaternion_to_rotation(y[..., 3:])  # (S, B, 3, 3)
    p = (K @ y[..., :3, None])  # (S, B, 3, 1)
    uvw = torch.baddbmm(
        p.transpose(0, 1).reshape(B, S * 3, 1), P.transpose(0, 1).reshape(B, S * 3, 3), X
    ).view(B, S, 3, -1)
    inv_z = 1.0 / uvw[:, :, 2].clamp(min=z_min)
    u = uvw[:, :, 0] * inv_z
    v = uvw[:, :, 1] * inv_z
    if lb is not None and ub is not None:
        u = torch.maximum(torch.minimum(u, ub[:, 0, None, None]), lb[:, 0, None, None])
        v = torch.maximum(torch.minimum(v, ub[:, 1, None, None]), lb[:, 1, None, None])
    du = (u - x[:, 0:1]) * w[:, 0:1]
    dv = (v - x[:, 1:2]) * w[:, 1:2]
    s_sq = du * du + dv * dv  # (B, S, N)
    return half_huber(s_sq, delta[:, None, None]).sum(dim=-1).transpose(0, 1)


def evaluate_cost(
    y: torch.Tensor,
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    *,
    delta: torch.Tensor,
    bounds: Bounds | None = None,
    z_min: float = 0.01,
    points_per_chunk: int = DEFAULT_POINTS_PER_CHUNK,
) -> torch.Tensor:
    """The cost f(y) of many candidate poses per RoI.

    y: (..., B, 7) (any leading sample dims), x3d (B, N, 3), x2d (B, N, 2), w2d (B, N, 2),
    K (B, 3, 3), delta (B,), bounds ``(lb, ub)`` each (B, 2) or None -> (..., B).

    Differentiable w.r.t. y, x3d, x2d, w2d and delta. Samples are processed in chunks of about
    ``points_per_chunk`` (sample, RoI, point) triples; when gradients are needed and there is more
    than one chunk, each chunk is checkpointed (recomputed in backward) so that memory stays one
    chunk's worth of temporaries.
    """
    lead = y.shape[:-2]
    B, N = x3d.shape[:2]
    y_flat = y.reshape(-1, B, 7)
    S = y_flat.shape[0]
    per_chunk = max(1, points_per_chunk // max(1, B * N))
    lb, ub = (bounds if bounds is not None else (None, None))
    X, x, w = x3d.transpose(1, 2), x2d.transpose(1, 2).contiguous(), w2d.transpose(1, 2).contiguous()
    tensors = (y_flat, x3d, x2d, w2d, K, delta, lb, ub)
    needs_grad = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)
    if not needs_grad and bounds is None:
        # Inference (AMIS samples, candidate selection): the fused no-grad kernel, ~6x faster.
        return sample_cost(y_flat, x3d, x2d, w2d, K, delta=delta, z_min=z_min).reshape(lead + (B,))
    out = []
    for start in range(0, S, per_chunk):
        args = (y_flat[start : start + per_chunk], X, x, w, K, delta, lb, ub, z_min)
        if needs_grad and S > per_chunk:
            out.append(checkpoint(_cost_chunk, *args, use_reentrant=False))
        else:
            out.append(_cost_chunk(*args))
    return torch.cat(out, dim=0).reshape(lead + (B,))


@dataclass(frozen=True)
class PlanarProblem:
    """A batch of PnP problems in the solver's channel-first layout, prepared once per solve.

    X (B, 3, N) object points; xu, xv, wu, wv (B, N) pixel coordinates and weights per axis;
    K (B, 3, 3); skew_free: K[:, 0, 1] == 0 everywhere; delta (B, 1); bounds ``(lb, ub)`` (B, 2)
    each or None; z_min.
    """

    X: torch.Tensor
    xu: torch.Tensor
    xv: torch.Tensor
    wu: torch.Tensor
    wv: torch.Tensor
    K: torch.Tensor
    skew_free: bool
    delta: torch.Tensor
    bounds: Bounds | None
    z_min: float


def planar_problem(
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    *,
    delta: torch.Tensor,
    bounds: Bounds | None = None,
    z_min: float = 0.01,
) -> PlanarProblem:
    """Re-layout (B, N, ·) inputs once per solve (differentiable)."""
    x = x2d.transpose(1, 2).contiguous()
    w = w2d.transpose(1, 2).contiguous()
    return PlanarProblem(
        X=x3d.transpose(1, 2).contiguous(), xu=x[:, 0], xv=x[:, 1], wu=w[:, 0], wv=w[:, 1], K=K,
        skew_free=bool((K[:, 0, 1] == 0).all()), delta=delta[:, None], bounds=bounds, z_min=z_min,
    )


def _planar_linearize(
    y: torch.Tensor, prob: PlanarProblem, clip_jac: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> cost (B,), robust residuals (B, N, 2) [r_u, r_v], robust Jacobian rows (B, 12, N)."""
    proj = project_planar(y, prob.X, prob.K, z_min=prob.z_min, bounds=prob.bounds)
    du = (proj.u - prob.xu) * prob.wu
    dv = (proj.v - prob.xv) * prob.wv
    s_sq = du * du + dv * dv  # (B, N)
    d = prob.delta
    s = s_sq.clamp(min=1e-30).sqrt()
    # ρ = ½ s² − ½ relu(s − δ)² (half-Huber) and the Ceres factor sqrt(min(1, δ/s)), sharing s.
    excess = torch.relu(s - d)
    cost = 0.5 * (s_sq - excess * excess).sum(dim=-1)
    rho = (d / s).clamp(max=1.0).sqrt()
    su = prob.wu * rho
    sv = prob.wv * rho
    if clip_jac:
        su = su.masked_fill(proj.u_clipped, 0.0)
        sv = sv.masked_fill(proj.v_clipped, 0.0)
    J = planar_jacobian(proj, prob.K, su, sv, skew_free=prob.skew_free)
    return cost, torch.stack([du * rho, dv * rho], dim=-1), J


def normal_equations(
    y: torch.Tensor, prob: PlanarProblem, *, clip_jac: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cost f(y) (B,), H = J̃ᵀJ̃ (B, 6, 6) and g = J̃ᵀr̃ (B, 6) at y (B, 7), without forming the
    point-major (B, 2N, 6) Jacobian. Differentiable."""
    cost, r, J = _planar_linearize(y, prob, clip_jac)
    G = J @ J.transpose(1, 2)  # (B, 12, 12): the u-u and v-v blocks are the two halves of H
    Jr = J @ r  # (B, 12, 2)
    return cost, G[:, :6, :6] + G[:, 6:, 6:], Jr[:, :6, 0] + Jr[:, 6:, 1]


@dataclass(frozen=True)
class LinearizedCost:
    """Robustified residuals and Jacobian at one pose per RoI, point-major (u_0, v_0, u_1, ...).

    residual (B, 2N), jacobian (B, 2N, 6) w.r.t. [δt, δθ], cost (B,) = f(y) (exact half-Huber).
    """

    residual: torch.Tensor
    jacobian: torch.Tensor
    cost: torch.Tensor


def linearize(
    y: torch.Tensor,
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    *,
    delta: torch.Tensor,
    bounds: Bounds | None = None,
    z_min: float = 0.01,
    clip_jac: bool = True,
) -> LinearizedCost:
    """Residuals r̃ = sqrt(ρ′) · w ∘ (π − x), Jacobian J̃ = sqrt(ρ′) · w ∘ ∂π/∂δ and the cost.

    y: (B, 7); others as in ``evaluate_cost``. Differentiable.
    """
    prob = planar_problem(x3d, x2d, w2d, K, delta=delta, bounds=bounds, z_min=z_min)
    cost, r, J = _planar_linearize(y, prob, clip_jac)
    B = y.shape[0]
    return LinearizedCost(
        residual=r.reshape(B, -1),
        jacobian=J.unflatten(1, (2, 6)).permute(0, 3, 1, 2).reshape(B, -1, 6),
        cost=cost,
    )


def residuals_and_jacobian(
    y: torch.Tensor,
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    *,
    delta: torch.Tensor,
    bounds: Bounds | None = None,
    z_min: float = 0.01,
    clip_jac: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Huber-weighted residuals (B, 2N) and Jacobian (B, 2N, 6) at y: (B, 7); see ``linearize``."""
    lin = linearize(y, x3d, x2d, w2d, K, delta=delta, bounds=bounds, z_min=z_min, clip_jac=clip_jac)
    return lin.residual, lin.jacobian
