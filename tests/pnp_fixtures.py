"""Synthetic PnP problems shared by the sampling tests (``test_pnp_amis``, ``test_pnp_distribution``,
``test_pnp_kl_loss``): random points, poses and pixel noise, and the LM mode they start from."""

from __future__ import annotations

import torch

from eprogdr.pnp.cost import huber_delta
from eprogdr.pnp.levenberg_marquardt import LMOptions, levenberg_marquardt
from eprogdr.pnp.pose_vector import yvec_to_matrix

FOCAL = 500.0


def make_problem(
    B: int,
    N: int,
    *,
    sigma: float = 1.0,
    weight: float | None = None,
    dtype: torch.dtype = torch.float64,
    seed: int = 0,
):
    """B random PnP problems: N points in a 10 cm cube at 0.5–0.8 m, 128x96 camera, Gaussian pixel noise σ.

    Returns (x3d, x2d, w2d, K, y_true (B, 7)); w2d = ``weight`` (default 1/σ, the matching likelihood).
    """
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    x3d = (torch.rand(B, N, 3, generator=g, dtype=f64) - 0.5) * 0.1
    q = torch.nn.functional.normalize(torch.randn(B, 4, generator=g, dtype=f64), dim=-1)
    t = torch.stack(
        [
            (torch.rand(B, generator=g, dtype=f64) - 0.5) * 0.1,
            (torch.rand(B, generator=g, dtype=f64) - 0.5) * 0.1,
            0.5 + 0.3 * torch.rand(B, generator=g, dtype=f64),
        ],
        -1,
    )
    y = torch.cat([t, q], -1)
    K = torch.tensor([[FOCAL, 0, 64], [0, FOCAL, 48], [0, 0, 1.0]], dtype=f64).expand(B, 3, 3).clone()
    T = yvec_to_matrix(y)
    xc = x3d @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    x2d = (xc @ K.transpose(1, 2))[..., :2] / xc[..., 2:]
    if sigma > 0:
        x2d = x2d + sigma * torch.randn(B, N, 2, generator=g, dtype=f64)
    w = weight if weight is not None else 1.0 / sigma
    w2d = torch.full((B, N, 2), w, dtype=f64)
    return x3d.to(dtype), x2d.to(dtype), w2d.to(dtype), K.to(dtype), y.to(dtype)


def solve_mode(x3d, x2d, w2d, K, y0):
    """LM (10 trust-region iterations) from y0: (y, cost, cov_internal, delta)."""
    delta = huber_delta(w2d, x2d)
    opts = LMOptions(num_iter=10, compute_gn_step=False)
    res = levenberg_marquardt(y0, x3d, x2d, w2d, K, opts, delta=delta)
    return res.y, res.cost, res.cov_internal, delta
