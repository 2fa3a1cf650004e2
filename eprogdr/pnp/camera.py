"""Pinhole projection of object points under the pose vector ``y``, with EPro-PnP's z clamp,
optional projection bounds, and the analytic Jacobian w.r.t. the local increment of
``pose_vector.apply_increment`` (EPro-PnP (Chen et al., CVPR 2022)).

Written by hand (not with autograd) because the solver needs the (2N × 6) Jacobian of every RoI at
every iteration; the closed form is a few elementwise ops. The solver-facing functions work on
channel-first "planar" tensors (B, 3, N): every elementwise op then runs over contiguous (B, N)
planes instead of small strided trailing dims, which is several times faster on CPU.

Jacobian: ``∂uv/∂x_cam = (K_{1:2} − uv e_3ᵀ) / z`` (skew allowed), ``∂x_cam/∂δt = I``,
``∂x_cam/∂δθ = [2 R X]_×``; a row ``a`` of ``∂uv/∂x_cam`` times ``[q]_×`` is ``a × q``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from eprogdr.pnp.pose_vector import quaternion_to_rotation

Bounds = tuple[torch.Tensor, torch.Tensor]
"""``(lb, ub)``, each (B, 2) in pixels: projections are clamped to ``[lb, ub]`` per image axis."""


def transform_points(y: torch.Tensor, x3d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """y: (B, 7), x3d: (B, N, 3) -> (x_cam (B, N, 3), R X (B, N, 3))."""
    R = quaternion_to_rotation(y[..., 3:])
    rotated = x3d @ R.transpose(-1, -2)
    return rotated + y[..., None, :3], rotated


def project(
    x_cam: torch.Tensor, K: torch.Tensor, *, z_min: float = 0.01, bounds: Bounds | None = None
) -> torch.Tensor:
    """x_cam (B, N, 3), K (B, 3, 3) -> uv (B, N, 2) = (K x_cam)_{1:2} / max(z, z_min), clamped to bounds."""
    uv = (x_cam @ K[..., :2, :].transpose(-1, -2)) / x_cam[..., 2:3].clamp(min=z_min)
    if bounds is not None:
        uv = torch.maximum(torch.minimum(uv, bounds[1][..., None, :]), bounds[0][..., None, :])
    return uv


@dataclass(frozen=True)
class PlanarProjection:
    """Projection of B × N points, planar. u, v, inv_z: (B, N); q = 2 R X: (B, 3, N) (the rotation
    Jacobian's lever arm); z_clipped, u_clipped, v_clipped: (B, N) bool (u/v_clipped include z_clipped)."""

    u: torch.Tensor
    v: torch.Tensor
    inv_z: torch.Tensor
    q: torch.Tensor
    z_clipped: torch.Tensor
    u_clipped: torch.Tensor
    v_clipped: torch.Tensor


def project_planar(
    y: torch.Tensor, X: torch.Tensor, K: torch.Tensor, *, z_min: float = 0.01, bounds: Bounds | None = None
) -> PlanarProjection:
    """y (B, 7), X (B, 3, N) object points channel-first, K (B, 3, 3) -> PlanarProjection.

    One batched matmul [K R; 2 R] X + [K t; 0] gives the homogeneous pixels and 2 R X together.
    """
    R = quaternion_to_rotation(y[:, 3:])
    M = torch.cat([K @ R, 2.0 * R], dim=1)  # (B, 6, 3)
    offset = torch.cat([K @ y[:, :3, None], torch.zeros_like(y[:, :3, None])], dim=1)
    out = torch.baddbmm(offset, M, X)  # (B, 6, N)
    z_raw = out[:, 2]
    z_clipped = z_raw < z_min
    inv_z = 1.0 / z_raw.clamp(min=z_min)
    u = out[:, 0] * inv_z
    v = out[:, 1] * inv_z
    u_clipped, v_clipped = z_clipped, z_clipped
    if bounds is not None:
        lb, ub = bounds
        u_clipped = u_clipped | (u < lb[:, 0:1]) | (u > ub[:, 0:1])
        v_clipped = v_clipped | (v < lb[:, 1:2]) | (v > ub[:, 1:2])
        u = torch.maximum(torch.minimum(u, ub[:, 0:1]), lb[:, 0:1])
        v = torch.maximum(torch.minimum(v, ub[:, 1:2]), lb[:, 1:2])
    return PlanarProjection(u, v, inv_z, out[:, 3:], z_clipped, u_clipped, v_clipped)


def planar_jacobian(
    proj: PlanarProjection,
    K: torch.Tensor,
    scale_u: torch.Tensor,
    scale_v: torch.Tensor,
    *,
    skew_free: bool | None = None,
) -> torch.Tensor:
    """Rows of ∂u/∂δ and ∂v/∂δ, each multiplied by a per-point scale (B, N) (weights, robust factor;
    pass zeros to clip a row). -> (B, 12, N): rows 0-5 ∂u/∂[δt, δθ], rows 6-11 ∂v/∂[δt, δθ], built
    with a single copy (stack) so that JᵀJ is one batched matmul. ``skew_free`` (K[0, 1] == 0 for
    all RoIs; checked when None) drops the skew terms."""
    if skew_free is None:
        skew_free = bool((K[:, 0, 1] == 0).all())
    cu = scale_u * proj.inv_z
    cv = scale_v * proj.inv_z
    # a_u = cu·(f_x, s, c_x − u), a_v = cv·(0, f_y, c_y − v); rotation columns a × q, q = 2 R X.
    au0 = cu * K[:, 0, 0:1]
    au2 = cu * (K[:, 0, 2:3] - proj.u)
    av1 = cv * K[:, 1, 1:2]
    av2 = cv * (K[:, 1, 2:3] - proj.v)
    qx, qy, qz = proj.q[:, 0], proj.q[:, 1], proj.q[:, 2]
    zero = torch.zeros_like(av1)
    if skew_free:
        u_rows = [au0, zero, au2, -au2 * qy, au2 * qx - au0 * qz, au0 * qy]
    else:
        au1 = cu * K[:, 0, 1:2]
        u_rows = [au0, au1, au2, au1 * qz - au2 * qy, au2 * qx - au0 * qz, au0 * qy - au1 * qx]
    v_rows = [zero, av1, av2, av1 * qz - av2 * qy, av2 * qx, -av1 * qx]
    return torch.stack(u_rows + v_rows, dim=1)


def project_with_jacobian(
    y: torch.Tensor,
    x3d: torch.Tensor,
    K: torch.Tensor,
    *,
    z_min: float = 0.01,
    bounds: Bounds | None = None,
    clip_jac: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Projection and its Jacobian w.r.t. δ = [δt, δθ], point-major layout.

    y: (B, 7), x3d: (B, N, 3), K: (B, 3, 3) -> uv (B, N, 2), J (B, N, 2, 6). With ``clip_jac`` the
    rows of z-clipped or bounded coordinates are zero (EPro-PnP ``clip_jac``).
    """
    proj = project_planar(y, x3d.transpose(1, 2), K, z_min=z_min, bounds=bounds)
    ones = torch.ones_like(proj.u)
    su = ones.masked_fill(proj.u_clipped, 0.0) if clip_jac else ones
    sv = ones.masked_fill(proj.v_clipped, 0.0) if clip_jac else ones
    J = planar_jacobian(proj, K, su, sv)
    uv = torch.stack([proj.u, proj.v], dim=-1)
    return uv, J.unflatten(1, (2, 6)).permute(0, 3, 1, 2)
