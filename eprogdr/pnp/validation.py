"""Input checks for ``solve_pnp``.

Policy (documented in docs/pnp.md):
- Problems with the *call* raise ``InputError`` naming the argument (and the first bad RoI): wrong
  shapes, dtypes or devices, fewer than 4 points (N < 4), NaN/inf anywhere, negative weights, and a
  singular or non-pinhole K (``eprogdr.geometry.pinhole_violations``, the structural part of the one
  intrinsics rule that the loaders and the estimator apply in full). There is nothing sensible to
  return for these.
- Problems with the *data of one RoI* are flagged: ``valid[b] = False`` with a reason string, and the
  other RoIs are solved normally, so one degenerate detection does not fail a batch. These are: all
  weights zero, fewer than 4 points with positive weight, collinear or coincident 3D points, image
  points collapsed to a line or a point (3D points coplanar with the camera centre, or so far away
  that they project to one spot), and, after solving, points behind the camera or a non-finite or
  singular result. ``SolverOptions(on_degenerate="raise")`` turns flags into an ``InputError``.
"""

from __future__ import annotations

import torch

from eprogdr.errors import InputError
from eprogdr.geometry import pinhole_violations
from eprogdr.pnp.camera import transform_points

MIN_POINTS = 4
RELATIVE_RANK_TOL = 1e-6
"""σ_min/σ_max of a centred point set below this counts as rank-deficient (collinear)."""
MIN_IMAGE_SPREAD_PX = 1e-3
"""RMS image spread (pixels) below which the points count as projected to one spot."""
MIN_OBJECT_SPREAD_M = 1e-9


def check_inputs(x3d: torch.Tensor, x2d: torch.Tensor, w2d: torch.Tensor, K: torch.Tensor) -> None:
    """Raise ``InputError(field=<argument>)`` for call-level problems (see module docstring)."""
    for name, t in (("x3d", x3d), ("x2d", x2d), ("w2d", w2d), ("K", K)):
        if not isinstance(t, torch.Tensor):
            raise InputError(f"expected a torch.Tensor, got {type(t).__name__}", field=name)
        if not t.is_floating_point():
            raise InputError(f"expected a floating-point tensor, got {t.dtype}", field=name)
    if x3d.dim() != 3 or x3d.shape[-1] != 3:
        raise InputError(f"expected shape (B, N, 3), got {tuple(x3d.shape)}", field="x3d")
    B, N = x3d.shape[:2]
    for name, t, shape in (("x2d", x2d, (B, N, 2)), ("w2d", w2d, (B, N, 2)), ("K", K, (B, 3, 3))):
        if tuple(t.shape) != shape:
            raise InputError(
                f"expected shape {shape} to match x3d {tuple(x3d.shape)}, got {tuple(t.shape)}", field=name
            )
        if t.device != x3d.device:
            raise InputError(f"expected device {x3d.device} (that of x3d), got {t.device}", field=name)
    if B == 0:
        raise InputError("expected at least one RoI (B >= 1), got B = 0", field="x3d")
    if N < MIN_POINTS:
        raise InputError(f"PnP needs at least {MIN_POINTS} points per RoI, got N = {N}", field="x3d")
    for name, t in (("x3d", x3d), ("x2d", x2d), ("w2d", w2d), ("K", K)):
        bad = ~torch.isfinite(t).flatten(1).all(dim=1)
        if bool(bad.any()):
            raise InputError(f"contains NaN or inf (first in RoI {int(bad.nonzero()[0, 0])})", field=name)
    neg = (w2d < 0).flatten(1).any(dim=1)
    if bool(neg.any()):
        raise InputError(f"weights must be >= 0 (negative in RoI {int(neg.nonzero()[0, 0])})", field="w2d")
    _check_intrinsics(K)


def _check_intrinsics(K: torch.Tensor) -> None:
    # The structural rule of every K (eprogdr.geometry.pinhole_violations); no plausibility bounds here:
    # an extreme focal length fails only its RoI (flagged after solving), the loaders refuse it up front.
    Kd = K.detach().double().cpu().numpy()
    not_pinhole, singular = pinhole_violations(Kd)
    if not_pinhole.any():
        b = int(not_pinhole.nonzero()[0][0])
        raise InputError(
            f"bottom row must be [0, 0, 1] (pinhole), got {Kd[b, 2].tolist()} in RoI {b}", field="K"
        )
    if singular.any():
        b = int(singular.nonzero()[0][0])
        raise InputError(
            f"singular or invalid intrinsics in RoI {b}: expected f_x > 0, f_y > 0, K[1,0] = 0, got "
            f"{Kd[b].tolist()}",
            field="K",
        )


def degenerate_reasons(x3d: torch.Tensor, x2d: torch.Tensor, w2d: torch.Tensor) -> list[str]:
    """Per-RoI data degeneracies before solving: a list of B strings, '' where the RoI is usable."""
    used = w2d.detach().mean(dim=-1) > 0  # (B, N)
    count = used.sum(dim=-1)
    sv3 = _centred_singular_values(x3d.detach(), used)
    sv2 = _centred_singular_values(x2d.detach(), used)
    reasons = []
    sv3, sv2 = sv3.tolist(), sv2.tolist()
    for b, n in enumerate(count.tolist()):
        if n == 0:
            reasons.append("all weights are zero")
        elif n < MIN_POINTS:
            reasons.append(f"fewer than {MIN_POINTS} points with positive weight ({n})")
        elif sv3[b][0] < MIN_OBJECT_SPREAD_M or sv3[b][1] < RELATIVE_RANK_TOL * sv3[b][0]:
            reasons.append("3D points are collinear or coincident")
        elif sv2[b][0] < MIN_IMAGE_SPREAD_PX:
            reasons.append("2D points project to a single spot (points at infinity or coincident)")
        elif sv2[b][1] < RELATIVE_RANK_TOL * sv2[b][0]:
            reasons.append("2D points are collinear (3D points coplanar with the camera centre)")
        else:
            reasons.append("")
    return reasons


def _centred_singular_values(pts: torch.Tensor, used: torch.Tensor) -> torch.Tensor:
    """RMS singular values (B, D) of the used points of pts (B, N, D), descending, in float64.

    From the D x D second-moment matrix (eigenvalues = squared singular values): one small
    eigendecomposition per RoI instead of an SVD of the N x D point matrix.
    """
    pts = pts.double()
    m = used[..., None].double()
    n = m.sum(dim=1, keepdim=True).clamp(min=1.0)
    mean = (pts * m).sum(dim=1, keepdim=True) / n
    centred = (pts - mean) * m
    second = (centred.transpose(1, 2) @ centred) / n
    ev = torch.linalg.eigvalsh(second).flip(-1).clamp(min=0.0)
    return ev.sqrt()


def solution_reasons(
    y: torch.Tensor, x3d: torch.Tensor, w2d: torch.Tensor, solver_valid: torch.Tensor, z_min: float
) -> list[str]:
    """Per-RoI problems of a solution y (B, 7): non-finite/singular, or weighted points behind the camera."""
    x_cam, _ = transform_points(y.detach(), x3d.detach())
    used = w2d.detach().mean(dim=-1) > 0
    behind = ((x_cam[..., 2] <= z_min) & used).sum(dim=-1)
    reasons = []
    for ok, nb in zip(solver_valid.tolist(), behind.tolist(), strict=True):
        if not ok:
            reasons.append("solver produced a non-finite pose or cost, or a singular normal matrix")
        elif nb > 0:
            reasons.append(f"{nb} points are behind the camera at the solution")
        else:
            reasons.append("")
    return reasons


def check_bounds(bounds, x3d: torch.Tensor) -> None:
    """Raise ``InputError(field="bounds")`` unless bounds is None or ``(lb, ub)``, each (B, 2) finite
    tensors on x3d's device with lb < ub. Without this, a NaN bound surfaced as a misleading "solver
    produced a non-finite pose" flag and a (1, 2) bound silently broadcast over the batch."""
    if bounds is None:
        return
    if not isinstance(bounds, (tuple, list)) or len(bounds) != 2:
        raise InputError("expected None or a pair (lb, ub) of (B, 2) tensors", field="bounds")
    B = x3d.shape[0]
    for name, t in zip(("lb", "ub"), bounds, strict=True):
        if not isinstance(t, torch.Tensor) or not t.is_floating_point():
            raise InputError(f"{name}: expected a floating-point torch.Tensor", field="bounds")
        if tuple(t.shape) != (B, 2):
            raise InputError(f"{name}: expected shape {(B, 2)}, got {tuple(t.shape)}", field="bounds")
        if t.device != x3d.device:
            raise InputError(
                f"{name}: expected device {x3d.device} (that of x3d), got {t.device}", field="bounds"
            )
        bad = ~torch.isfinite(t).all(dim=1)
        if bool(bad.any()):
            raise InputError(
                f"{name}: contains NaN or inf (first in RoI {int(bad.nonzero()[0, 0])})", field="bounds"
            )
    inverted = ~(bounds[0] < bounds[1]).all(dim=1)
    if bool(inverted.any()):
        raise InputError(
            f"expected lb < ub on both axes (not in RoI {int(inverted.nonzero()[0, 0])})", field="bounds"
        )


def check_pose_vector(y: torch.Tensor, B: int, field: str) -> None:
    """Raise ``InputError(field=field)`` unless y is a finite (B, 7) ``[t, q_wxyz]`` with a non-zero q."""
    if not isinstance(y, torch.Tensor) or not y.is_floating_point():
        raise InputError("expected a floating-point torch.Tensor", field=field)
    if tuple(y.shape) != (B, 7):
        raise InputError(f"expected shape {(B, 7)} = [t, q_wxyz] per RoI, got {tuple(y.shape)}", field=field)
    bad = ~torch.isfinite(y).all(dim=1)
    if bool(bad.any()):
        raise InputError(f"contains NaN or inf (first in RoI {int(bad.nonzero()[0, 0])})", field=field)
    zero_q = y[:, 3:].norm(dim=1) < 1e-12
    if bool(zero_q.any()):
        raise InputError(f"quaternion is zero in RoI {int(zero_q.nonzero()[0, 0])}", field=field)


def check_same_dtype(x3d: torch.Tensor, **others: torch.Tensor) -> None:
    """Raise ``InputError`` naming the first tensor whose dtype differs from x3d's (paths that do not
    cast, such as the training layer, would otherwise fail deep inside a matmul)."""
    for name, t in others.items():
        if t is not None and t.dtype != x3d.dtype:
            raise InputError(f"expected dtype {x3d.dtype} (that of x3d), got {t.dtype}", field=name)
