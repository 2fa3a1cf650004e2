"""Vectorized SE(3) right Jacobians in GTSAM's ``Pose3`` convention (``ξ = [ω, v]``).

``gtsam.Pose3.LogmapDerivative`` exists only per pose in Python; the mixture factors need it for
every component of every detection at each iteration (10⁴ poses), so it is written here in NumPy
and tested against gtsam. ``Log(Exp(ξ) Exp(δ)) ≈ ξ + J_r⁻¹(ξ) δ``.
"""

from __future__ import annotations

import numpy as np

from eprogdr.geometry import hat, so3_log

# Below this angle the closed forms lose digits to cancellation (q3 ~ θ⁵/θ⁵); the series are
# exact to ~θ⁶ ≈ 1e-8 relative there.
_SMALL = 0.05


def _coefficients(th: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Series-safe scalar coefficients of the SO(3)/SE(3) Jacobians, th: (...,)."""
    small = th < _SMALL
    t = np.where(small, 1.0, th)
    t2, s, c = t * t, np.sin(t), np.cos(t)
    th2 = th * th
    th4 = th2 * th2
    b = np.where(small, 0.5 - th2 / 24.0 + th4 / 720.0, (1.0 - c) / t2)  # (1 - cos)/θ²
    a = np.where(small, 1.0 / 6.0 - th2 / 120.0 + th4 / 5040.0, (t - s) / (t2 * t))  # (θ - sin)/θ³
    q2 = np.where(small, 1.0 / 24.0 - th2 / 720.0 + th4 / 40320.0, (t2 + 2.0 * c - 2.0) / (2.0 * t2 * t2))
    q3 = np.where(
        small, 1.0 / 120.0 - th2 / 2520.0 + th4 / 120960.0, (2.0 * t - 3.0 * s + t * c) / (2.0 * t2 * t2 * t)
    )
    return a, b, q2, q3, small


def se3_left_jacobian(xi: np.ndarray) -> np.ndarray:
    """Left Jacobian J_l(ξ): (..., 6, 6) of ξ: (..., 6), [ω, v] ordering (Barfoot's Q block)."""
    xi = np.asarray(xi, dtype=np.float64)
    w, v = xi[..., :3], xi[..., 3:]
    th = np.linalg.norm(w, axis=-1)
    a, b, q2, q3, _ = _coefficients(th)
    W, Vh = hat(w), hat(v)
    a, b, q2, q3 = (x[..., None, None] for x in (a, b, q2, q3))
    WW = W @ W
    J3 = np.eye(3) + b * W + a * WW
    WV, VW = W @ Vh, Vh @ W
    WVW = WV @ W
    Q = 0.5 * Vh + a * (WV + VW + WVW) + q2 * (WW @ Vh + VW @ W - 3.0 * WVW) + q3 * (WVW @ W + W @ WVW)
    J = np.zeros(xi.shape[:-1] + (6, 6))
    J[..., :3, :3] = J3
    J[..., 3:, 3:] = J3
    J[..., 3:, :3] = Q
    return J


def se3_right_jacobian(xi: np.ndarray) -> np.ndarray:
    """Right Jacobian J_r(ξ) = J_l(-ξ): (..., 6, 6), as ``gtsam.Pose3.ExpmapDerivative``."""
    return se3_left_jacobian(-np.asarray(xi, dtype=np.float64))


def se3_right_jacobian_inverse(xi: np.ndarray) -> np.ndarray:
    """J_r⁻¹(ξ): (..., 6, 6), as ``gtsam.Pose3.LogmapDerivative`` (block-triangular inverse)."""
    xi = np.asarray(xi, dtype=np.float64)
    J = se3_right_jacobian(xi)
    Ainv = _so3_left_jacobian_inverse(-xi[..., :3])  # J_r(ω)⁻¹ = J_l(−ω)⁻¹
    out = np.zeros_like(J)
    out[..., :3, :3] = Ainv
    out[..., 3:, 3:] = Ainv
    out[..., 3:, :3] = -Ainv @ J[..., 3:, :3] @ Ainv
    return out


def _so3_left_jacobian_inverse(w: np.ndarray) -> np.ndarray:
    """J_l⁻¹(ω) = I − ½W + (1/θ² − (1 + cos θ)/(2θ sin θ)) W², (..., 3, 3)."""
    th = np.linalg.norm(w, axis=-1)
    small = th < _SMALL
    t = np.where(small, 1.0, th)
    s = np.sin(t)
    s = np.where(np.abs(s) < 1e-12, 1e-12, s)
    d = np.where(
        small, 1.0 / 12.0 + th**2 / 720.0 + th**4 / 30240.0, 1.0 / t**2 - (1.0 + np.cos(t)) / (2.0 * t * s)
    )
    W = hat(w)
    return np.eye(3) - 0.5 * W + d[..., None, None] * (W @ W)


def pose_log(T: np.ndarray) -> np.ndarray:
    """Log of T: (..., 4, 4) -> ξ (..., 6) = [ω, v], as ``gtsam.Pose3.Logmap``; the closed-form
    inverse of the SO(3) left Jacobian replaces a batched linear solve (3x faster)."""
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[..., :3, :3])
    v = (_so3_left_jacobian_inverse(w) @ T[..., :3, 3:4])[..., 0]
    return np.concatenate([w, v], -1)
