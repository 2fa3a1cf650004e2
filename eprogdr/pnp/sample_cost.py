"""Inference-only evaluation of the half-Huber PnP cost at many candidate poses per RoI (AMIS samples).

Same function as ``cost.evaluate_cost`` without bounds (``docs/pnp.md``), computed for throughput when no
gradient is needed: with P = K R and p = K t per sample, and the per-point weights folded into the
homogeneous points, one batched matmul gives the three rows ``w_x·(P X + p)_x``, ``w_y·(P X + p)_y`` and
``z = (P X + p)_z`` as contiguous (samples × points) blocks, so

    r_x = w_x·u − w_x·x = G_x / max(z, z_min) − (w ∘ x2d)_x,      (likewise r_y),
    ρ_δ(s) = m·(s − m/2) with m = min(s, δ)   (= ½s² for s ≤ δ, δs − ½δ² above).

Blocks of ~2^17 (sample, point) pairs per thread keep the temporaries in cache. Measured (process CPU time,
one thread, shared 2-core machine), B = 64, 512 samples: N = 4096 1.07 s vs 6.6 s for ``evaluate_cost``,
N = 512 0.15 s vs 0.81 s. ``evaluate_cost`` also serves autograd and bounds and is used whenever either is
needed.
"""

from __future__ import annotations

import torch

from eprogdr.pnp.pose_vector import quaternion_to_rotation

DEFAULT_PAIRS_PER_CHUNK = 1 << 17
"""(sample, point) pairs per block and per torch thread: ~512 KB per temporary, so a block stays in cache."""


def sample_cost(
    y: torch.Tensor,
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    *,
    delta: torch.Tensor,
    z_min: float = 0.01,
    pairs_per_chunk: int | None = None,
) -> torch.Tensor:
    """f(y) for y (S, B, 7) = [t, q_wxyz]; x3d (B, N, 3), x2d, w2d (B, N, 2), K (B, 3, 3) pinhole, delta (B,).

    Returns (S, B), no gradient. K must have bottom row [0, 0, 1] (checked by ``validation.check_inputs``).
    ``pairs_per_chunk`` defaults to ``DEFAULT_PAIRS_PER_CHUNK`` times ``torch.get_num_threads()``.
    """
    if pairs_per_chunk is None:
        pairs_per_chunk = DEFAULT_PAIRS_PER_CHUNK * torch.get_num_threads()
    with torch.no_grad():
        S, B = y.shape[:2]
        N = x3d.shape[1]
        xh = torch.cat([x3d, torch.ones_like(x3d[..., :1])], -1)  # (B, N, 4)
        # (B, 3, 4, N): rows weighted by w_x, by w_y, and unweighted (depth).
        pts = torch.stack([w2d[..., :1] * xh, w2d[..., 1:] * xh, xh], 1).transpose(-1, -2).contiguous()
        target = (w2d * x2d).transpose(1, 2).contiguous()  # (B, 2, N)
        proj = torch.cat([K @ quaternion_to_rotation(y[..., 3:]), K @ y[..., :3, None]], -1)  # (S, B, 3, 4)
        proj = proj.permute(1, 2, 0, 3).contiguous()  # (B, 3, S, 4)
        out = torch.empty(B, S, dtype=y.dtype, device=y.device)
        # Blocks of (RoIs x samples) with about pairs_per_chunk (sample, point) pairs: samples first (a
        # longer matmul), then as many RoIs as fit.
        ss = min(S, max(1, pairs_per_chunk // max(1, N)))
        bb = min(B, max(1, pairs_per_chunk // max(1, ss * N)))
        for b0 in range(0, B, bb):
            pts_b, target_b = pts[b0 : b0 + bb], target[b0 : b0 + bb]
            d = delta[b0 : b0 + bb, None, None]
            for s0 in range(0, S, ss):
                g = torch.matmul(proj[b0 : b0 + bb, :, s0 : s0 + ss], pts_b)  # (bb, 3, ss, N)
                inv_z = g[:, 2].clamp_min(z_min).reciprocal_()
                rx = torch.addcmul(-target_b[:, 0:1], g[:, 0], inv_z)
                ry = torch.addcmul(-target_b[:, 1:2], g[:, 1], inv_z)
                s = torch.addcmul(rx * rx, ry, ry).sqrt_()
                m = torch.minimum(s, d)
                out[b0 : b0 + bb, s0 : s0 + ss] = (s - 0.5 * m).mul_(m).sum(-1)
        return out.T
