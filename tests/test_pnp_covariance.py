"""The internal Laplace covariance converted to GTSAM's Pose3 convention agrees with the empirical
covariance of sampled poses mapped through gtsam Pose3.Logmap(mode⁻¹ · sample), and the solver's
covariance matches the spread of its estimates over noise draws."""

from __future__ import annotations

import gtsam
import numpy as np
import torch

from eprogdr.pnp import internal_to_gtsam_covariance, solve_pnp
from eprogdr.pnp.pose_vector import apply_increment, matrix_to_yvec, yvec_to_matrix
from eprogdr.pnp.synthetic import make_problems

F64 = torch.float64


def _logmap_between(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """gtsam Pose3.Logmap(T_a⁻¹ · T_b) for each pair: (M, 4, 4) x2 -> (M, 6) = [ω, v]."""
    pairs = zip(T_a, T_b, strict=True)
    return np.stack([gtsam.Pose3.Logmap(gtsam.Pose3(a).between(gtsam.Pose3(b))) for a, b in pairs])


def _relative_error(A: np.ndarray, B: np.ndarray) -> float:
    """Largest |eig(B⁻¹ A) − 1|: scale-free across the 6 very differently sized axes."""
    L = np.linalg.cholesky(B)
    W = np.linalg.solve(L, np.linalg.solve(L, A).T)
    return float(np.abs(np.linalg.eigvalsh(0.5 * (W + W.T)) - 1.0).max())


def test_conversion_matches_sampled_logmap():
    g = torch.Generator().manual_seed(0)
    p = make_problems(2, 10, seed=4)
    y = matrix_to_yvec(p.T_cam_obj)
    M = 20000
    for b in range(2):
        A = torch.randn(6, 6, generator=g, dtype=F64)
        scale = torch.tensor([2e-3, 2e-3, 5e-3, 1e-2, 2e-2, 1e-2], dtype=F64)  # m, m, m, "δθ" units
        cov_int = (A @ A.T / 6 + 0.2 * torch.eye(6, dtype=F64)) * scale[:, None] * scale[None, :]
        L = torch.linalg.cholesky(cov_int)
        xi = torch.randn(M, 6, generator=g, dtype=F64) @ L.T
        samples = yvec_to_matrix(apply_increment(y[b].expand(M, 7), xi))
        logs = _logmap_between(np.broadcast_to(p.T_cam_obj[b].numpy(), (M, 4, 4)), samples.numpy())
        emp = np.cov(logs.T)
        conv = internal_to_gtsam_covariance(cov_int[None], y[b : b + 1])[0].numpy()
        # Monte Carlo: eigenvalues of the whitened empirical covariance scatter by ~sqrt(2/M)·few.
        assert _relative_error(emp, conv) < 0.05
        assert np.allclose(logs.mean(axis=0), 0.0, atol=4 * np.sqrt(np.diag(conv) / M).max() + 1e-6)


def test_solver_covariance_matches_spread_of_estimates():
    """Same pose and points, 400 independent noise draws: Cov(Logmap(T_true⁻¹ T_est)) ≈ Laplace Σ."""
    base = make_problems(1, 256, seed=5, sigma_range=(1.0, 1.0))
    R = 400
    g = torch.Generator().manual_seed(1)
    x2d = base.x2d_clean.expand(R, -1, -1) + torch.randn(R, 256, 2, generator=g, dtype=F64)
    rep = lambda a: a.expand(R, *a.shape[1:]).contiguous()  # noqa: E731
    sol = solve_pnp(rep(base.x3d), x2d, rep(base.w2d), rep(base.K), compute_dtype=None)
    assert bool(sol.valid.all())
    logs = _logmap_between(rep(base.T_cam_obj).numpy(), sol.T_cam_obj.numpy())
    emp = np.cov(logs.T)
    laplace = sol.covariance.mean(dim=0).numpy()
    # 400 samples: whitened eigenvalues within ~±25 % (a wrong factor 2 in the rotation is ×4).
    assert _relative_error(emp, laplace) < 0.3
