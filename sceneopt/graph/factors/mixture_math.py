"""Vectorized mixture residuals (libRSF max-sum-mixture and max-mixture) and their Jacobians.

Everything is batched over N detections with K components each (max-sum-mixture: Pfeifer, Lange & Protzel,
RA-L 2021,
as in their libRSF):
component k has whitened residual r_k = R_k e_k (e_k the BetweenFactorPose3 error
Log(Z_k⁻¹ T_world_cam⁻¹ T_world_obj)) and scale c_k = w_k det R_k. With k* = argmax_k
(log c_k − ½‖r_k‖²) both models output [r_{k*}; ρ] ∈ ℝ⁷:

- max-sum: ρ = √(−2[log Σ_k c_k exp(−½(‖r_k‖² − ‖r_{k*}‖²)) − log(γ + D)]), γ = K·max c_k, D = 10,
  so ½‖·‖² = −log Σ_k c_k e^{−½‖r_k‖²} + log(γ + D) (exact mixture NLL + a constant);
  J_ρ = −(1/ρ) Σ_k π_k (r_{k*}ᵀJ_{k*} − r_kᵀJ_k), π the normalised summands (= responsibilities).
- max: ρ = √(−2 log(c_{k*}/max c)) with a zero Jacobian row.

Written by hand (not gtsam) so that one NumPy pass covers every detection of a scene; the
gtsam.CustomFactor wrappers call the same functions with N = 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from eprogdr.geometry import adjoint, invert_pose, se3_log, se3_right_jacobian_inverse
from sceneopt.methods import MixtureMethod

DAMPING_D = 10.0


def between_errors(
    T_world_cam: np.ndarray, T_world_obj: np.ndarray, Z: np.ndarray, jacobians: bool = True
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """BetweenFactorPose3 errors of every component and their Jacobians.

    T_world_cam, T_world_obj: (N, 4, 4); Z: (N, K, 4, 4) component means T_cam_obj.
    Returns e: (N, K, 6), H_cam: (N, K, 6, 6), H_obj: (N, K, 6, 6) w.r.t. the right
    perturbations T·Exp(δ) of the camera and the object (None when ``jacobians`` is False).
    """
    T_cam_obj = invert_pose(T_world_cam) @ T_world_obj  # (N, 4, 4)
    E = invert_pose(Z) @ T_cam_obj[:, None]
    e = se3_log(E)
    if not jacobians:
        return e, None, None
    H_obj = se3_right_jacobian_inverse(e)
    # Perturbing the camera: E' = E · Exp(−Ad(T_obj_cam) δc).
    H_cam = -H_obj @ adjoint(invert_pose(T_cam_obj))[:, None]
    return e, H_cam, H_obj


@dataclass(frozen=True, eq=False)
class MixtureResidual:
    """residual: (N, 7); jacobian: (N, 7, P) or None; error: (N,) = ½‖residual‖²;
    responsibilities: (N, K) (0 on padding); active: (N,) index k*; nonfinite: (N,) bool, True
    where ρ or its Jacobian row was not finite and was set to 0 (the solvers report these)."""

    residual: np.ndarray
    jacobian: np.ndarray | None
    error: np.ndarray
    responsibilities: np.ndarray
    active: np.ndarray
    nonfinite: np.ndarray


def mixture_residual(
    r: np.ndarray,
    log_c: np.ndarray,
    valid: np.ndarray,
    method: MixtureMethod = "max-sum",
    J: np.ndarray | None = None,
) -> MixtureResidual:
    """Mixture residuals of N detections.

    r: (N, K, 6) whitened component residuals; log_c: (N, K) log scales (−inf on padding);
    valid: (N, K) bool; J: (N, K, 6, P) Jacobians of r (optional); ``method`` is checked by the
    entry points (``sceneopt.methods``).
    """
    n = r.shape[0]
    s = np.einsum("nki,nki->nk", r, r)
    a = np.where(valid, log_c - 0.5 * s, -np.inf)  # (N, K) log summands
    active = np.argmax(a, axis=1)
    rows = np.arange(n)
    r_star = r[rows, active]  # (N, 6)
    s_star = s[rows, active]
    log_resp = a - logsumexp(a, axis=1, keepdims=True)
    resp = np.where(valid, np.exp(log_resp), 0.0)
    logc_max = np.max(np.where(valid, log_c, -np.inf), axis=1)
    if method == "max-sum":
        n_valid = valid.sum(axis=1)
        log_gamma_d = np.logaddexp(np.log(n_valid) + logc_max, np.log(DAMPING_D))
        log_sum = logsumexp(a, axis=1) + 0.5 * s_star
        rho2 = np.maximum(2.0 * (log_gamma_d - log_sum), 0.0)
        rho2 = np.where(n_valid > 1, rho2, 0.0)
    else:
        rho2 = np.maximum(2.0 * (logc_max - log_c[rows, active]), 0.0)
    # A non-finite ρ (overflowing log-scales) would poison the whole solve: it is set to 0 (the
    # detection keeps its r_{k*} term) and flagged, so the solver can say so in its notes.
    nonfinite = ~np.isfinite(rho2)
    rho2 = np.where(nonfinite, 0.0, rho2)
    rho = np.sqrt(rho2)
    residual = np.concatenate([r_star, rho[:, None]], axis=1)
    error = 0.5 * (s_star + rho2)
    jac = None
    if J is not None:
        p = J.shape[-1]
        jac = np.zeros((n, 7, p))
        J_star = J[rows, active]  # (N, 6, P)
        jac[:, :6] = J_star
        if method == "max-sum":
            g = np.einsum("nki,nkip->nkp", r, J)  # r_kᵀ J_k: (N, K, P)
            g_star = np.einsum("ni,nip->np", r_star, J_star)
            num = g_star - np.einsum("nk,nkp->np", resp, g)
            with np.errstate(divide="ignore", invalid="ignore"):
                jr = np.where(rho[:, None] > 1e-12, -num / rho[:, None], 0.0)
            bad_row = ~np.isfinite(jr).all(axis=1)
            nonfinite = nonfinite | bad_row
            jac[:, 6] = np.where(bad_row[:, None], 0.0, jr)
    return MixtureResidual(residual, jac, error, resp, active, nonfinite)


def whiten(e: np.ndarray, sqrt_info: np.ndarray) -> np.ndarray:
    """r_k = R_k e_k. e: (N, K, 6), sqrt_info: (N, K, 6, 6) -> (N, K, 6)."""
    return (sqrt_info @ e[..., None])[..., 0]


def mixture_nll(e: np.ndarray, covariance: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Exact GMM negative log-likelihood −log Σ_k w_k N(e_k; 0, Σ_k) (reference for tests).

    e: (N, K, 6); covariance: (N, K, 6, 6); weights: (N, K) -> (N,).
    """
    sign, logdet = np.linalg.slogdet(covariance)
    maha = np.einsum("nki,nki->nk", e, np.linalg.solve(covariance, e[..., None])[..., 0])
    logp = np.log(weights) - 0.5 * (maha + logdet + 6.0 * np.log(2.0 * np.pi))
    return -logsumexp(logp, axis=1)
