"""Initial poses for the PnP solver (EPro-PnP (Chen et al., CVPR 2022)): OpenCV EPnP on the top fraction of
points by
weight, random-sample LM (RSLM) proposals, and picking the lowest-cost candidate per RoI.

EPnP is OpenCV's (``cv2.solvePnP(..., SOLVEPNP_EPNP)``), called once per RoI: it has no batched
form. RSLM is batched torch, written here because it is EPro-PnP's own scheme (a RANSAC-like search
whose hypotheses are refined by a few LM steps on 16-point subsets).
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import roma
import torch

from eprogdr.pnp.camera import Bounds
from eprogdr.pnp.cost import evaluate_cost
from eprogdr.pnp.levenberg_marquardt import LMOptions, levenberg_marquardt
from eprogdr.pnp.pose_vector import xyzw_to_wxyz


def top_weight_indices(w2d: torch.Tensor, fraction: float, min_points: int) -> torch.Tensor:
    """Indices (B, k) of the k = max(ceil(fraction·N), min_points) points with the largest mean weight.

    w2d: (B, N, 2). k is capped at N.
    """
    N = w2d.shape[1]
    k = min(N, max(math.ceil(fraction * N), min_points))
    return w2d.mean(dim=-1).topk(k, dim=-1, sorted=False).indices


def epnp_init(
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    *,
    fraction: float = 0.2,
    min_points: int = 6,
) -> tuple[torch.Tensor, torch.Tensor, tuple[str, ...]]:
    """OpenCV EPnP per RoI on its top-``fraction`` points by mean weight.

    x3d (B, N, 3), x2d (B, N, 2), w2d (B, N, 2), K (B, 3, 3) -> (y (B, 7), ok (B,) bool, reasons:
    B strings, '' where ok). Where OpenCV fails or returns a non-finite pose, ok is False, the
    reason says which, and y is the centre-based translation with identity rotation (a finite
    pose whose cost will rank it last).
    """
    idx = top_weight_indices(w2d, fraction, min_points)
    gather = idx[..., None]
    obj = torch.gather(x3d, 1, gather.expand(-1, -1, 3)).detach().cpu().double().numpy()
    img = torch.gather(x2d, 1, gather.expand(-1, -1, 2)).detach().cpu().double().numpy()
    cams = K.detach().cpu().double().numpy()
    B = obj.shape[0]
    rvecs = np.zeros((B, 3))
    tvecs = np.zeros((B, 3))
    ok = np.zeros(B, dtype=bool)
    reasons = [""] * B
    for b in range(B):
        try:
            success, rvec, tvec = cv2.solvePnP(obj[b], img[b], cams[b], None, flags=cv2.SOLVEPNP_EPNP)
        except cv2.error as exc:
            reasons[b] = f"OpenCV EPnP raised: {str(exc).strip().splitlines()[-1]}"
            continue
        if success:
            rvecs[b], tvecs[b], ok[b] = rvec[:, 0], tvec[:, 0], True
        else:
            reasons[b] = "OpenCV EPnP reported no solution"
    finite = np.isfinite(rvecs).all(axis=1) & np.isfinite(tvecs).all(axis=1)
    for b in np.flatnonzero(ok & ~finite):
        reasons[b] = "OpenCV EPnP returned a non-finite pose"
    ok &= finite
    rvecs[~ok], tvecs[~ok] = 0.0, 0.0
    rvec_t = torch.from_numpy(rvecs).to(x3d)
    q = xyzw_to_wxyz(roma.rotvec_to_unitquat(rvec_t))
    y = torch.cat([torch.from_numpy(tvecs).to(x3d), q], dim=-1)
    ok_t = torch.from_numpy(ok).to(x3d.device)
    if ok.all():
        return y, ok_t, tuple(reasons)
    fallback = torch.cat([center_translation(x3d, x2d, w2d, K), _identity_quat(x3d, B)], dim=-1)
    return torch.where(ok_t[:, None], y, fallback), ok_t, tuple(reasons)


def center_translation(
    x3d: torch.Tensor, x2d: torch.Tensor, w2d: torch.Tensor, K: torch.Tensor, eps: float = 1e-6
) -> torch.Tensor:
    """RSLM's translation guess (EPro-PnP), over the points with positive weight. -> t (B, 3).

    With x̃ = K⁻¹ x2D: t = [mean(x̃), 1] · sqrt(2/3) · ‖std(X)‖ / ‖std(x̃)‖ (the sqrt(2/3) because
    the 3-axis 3D spread is seen through 2 image axes).
    """
    m = (w2d.mean(dim=-1) > 0).to(x3d.dtype)[..., None]  # (B, N, 1)
    n = m.sum(dim=1).clamp(min=1.0)
    xh = torch.cat([x2d, torch.ones_like(x2d[..., :1])], dim=-1)
    # An explicit 3x3 inverse: batched linalg.solve against (3, N) right-hand sides is far slower.
    xn = xh @ torch.linalg.inv(K).transpose(-1, -2)
    xn = xn[..., :2] / xn[..., 2:].clamp(min=eps)
    mean_2d = (xn * m).sum(dim=1) / n
    std_2d = (((xn - mean_2d[:, None]) ** 2 * m).sum(dim=1) / n).sqrt()
    mean_3d = (x3d * m).sum(dim=1) / n
    std_3d = (((x3d - mean_3d[:, None]) ** 2 * m).sum(dim=1) / n).sqrt()
    scale = math.sqrt(2.0 / 3.0) * std_3d.norm(dim=-1) / std_2d.norm(dim=-1).clamp(min=eps)
    return torch.cat([mean_2d, torch.ones_like(mean_2d[:, :1])], dim=-1) * scale[:, None]


def rslm_init(
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    *,
    delta: torch.Tensor,
    num_proposals: int = 128,
    num_points: int = 8,
    num_iter: int = 5,
    lm: LMOptions = LMOptions(),
    bounds: Bounds | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Random-sample LM proposals (EPro-PnP): (P, B, 7) candidate poses, not yet ranked.

    Each proposal draws ``num_points`` indices per RoI without replacement, with probability
    proportional to the mean weight, starts from ``center_translation`` and a uniformly random
    rotation, and runs ``num_iter`` LM iterations on that subset only.
    """
    B, N = x3d.shape[:2]
    P = num_proposals
    n = min(num_points, N)
    with torch.no_grad():
        prob = w2d.mean(dim=-1).clamp(min=0)
        prob = torch.where(prob.sum(dim=-1, keepdim=True) > 0, prob, torch.ones_like(prob))
        prob = prob.repeat(P, 1)  # (P·B, N), proposal-major
        idx = torch.multinomial(prob, n, replacement=False, generator=generator)
        rep = lambda a: a.repeat(P, *([1] * (a.dim() - 1)))  # noqa: E731
        sub = lambda a: torch.gather(rep(a), 1, idx[..., None].expand(-1, -1, a.shape[-1]))  # noqa: E731
        t0 = rep(center_translation(x3d, x2d, w2d, K))
        q0 = torch.randn(P * B, 4, dtype=x3d.dtype, device=x3d.device, generator=generator)
        q0 = q0 / q0.norm(dim=-1, keepdim=True)
        sub_bounds = None if bounds is None else (rep(bounds[0]), rep(bounds[1]))
        opts = dataclasses.replace(lm, num_iter=num_iter, compute_gn_step=False)
        res = levenberg_marquardt(
            torch.cat([t0, q0], dim=-1), sub(x3d), sub(x2d), sub(w2d), rep(K), opts,
            delta=rep(delta), bounds=sub_bounds,
        )
        return res.y.view(P, B, 7)


def select_lowest_cost(
    candidates: torch.Tensor,
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    *,
    delta: torch.Tensor,
    bounds: Bounds | None = None,
    z_min: float = 0.01,
) -> tuple[torch.Tensor, torch.Tensor]:
    """candidates (C, B, 7) -> (best y (B, 7), its cost (B,)). Non-finite candidates never win."""
    with torch.no_grad():
        finite = torch.isfinite(candidates).all(dim=-1)
        safe = torch.where(finite[..., None], candidates, _identity_pose_like(candidates))
        cost = evaluate_cost(safe, x3d, x2d, w2d, K, delta=delta, bounds=bounds, z_min=z_min)
        cost = torch.where(finite & torch.isfinite(cost), cost, torch.full_like(cost, math.inf))
        best = cost.argmin(dim=0)
        ar = torch.arange(candidates.shape[1], device=candidates.device)
        return candidates[best, ar], cost[best, ar]


def _identity_quat(like: torch.Tensor, B: int) -> torch.Tensor:
    q = torch.zeros(B, 4, dtype=like.dtype, device=like.device)
    q[:, 0] = 1.0
    return q


def _identity_pose_like(y: torch.Tensor) -> torch.Tensor:
    out = torch.zeros_like(y)
    out[..., 3] = 1.0
    out[..., 2] = 1.0
    return out
