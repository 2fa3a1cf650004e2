"""Rigid-transform helpers in NumPy, batched over leading dimensions.

Conventions (``shared/specs/conventions.md``): ``T_a_b`` maps points of frame ``b`` into
frame ``a``; tangent vectors follow GTSAM's ``Pose3``: ``T ⊕ ξ = T · Exp(ξ)``, with
``ξ = [ω, v]`` (rotation first). ``se3_exp``/``se3_log`` match ``gtsam.Pose3.Expmap``/
``Logmap`` and are written here (and tested against gtsam) because ``eprogdr`` must not
depend on the optimization side, and the multi-view layer needs them vectorized over
thousands of samples, which gtsam's per-pose Python calls are not.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-10


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """R: (..., 3, 3), t: (..., 3) -> T: (..., 4, 4)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """T: (..., 4, 4) rigid -> T^-1 (..., 4, 4), using R^T rather than a general inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """T: (..., 4, 4), pts: (N, 3) -> (..., N, 3)."""
    return np.einsum("...ij,nj->...ni", T[..., :3, :3], pts) + T[..., None, :3, 3]


def project_points(K: np.ndarray, pts_cam: np.ndarray) -> np.ndarray:
    """K: (3, 3), pts_cam: (..., N, 3) in the camera frame -> pixels (..., N, 2)."""
    uvw = pts_cam @ np.asarray(K, dtype=np.float64).T
    return uvw[..., :2] / uvw[..., 2:3]


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle in radians of R: (..., 3, 3), the cosine clipped to [-1, 1]."""
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))


def rotation_error(R: np.ndarray) -> np.ndarray:
    """Max deviation of R: (..., 3, 3) from orthonormality, and +inf where det <= 0."""
    R = np.asarray(R, dtype=np.float64)
    eye = np.eye(3)
    err = np.abs(np.swapaxes(R, -1, -2) @ R - eye).max(axis=(-2, -1))
    return np.where(np.linalg.det(R) > 0, err, np.inf)


def is_rotation(R: np.ndarray, atol: float = 1e-6) -> np.ndarray:
    """True where R: (..., 3, 3) is orthonormal within ``atol`` with det +1 (NaN counts as False)."""
    err = rotation_error(R)
    return np.isfinite(err) & (err <= atol)


def hat(w: np.ndarray) -> np.ndarray:
    """w: (..., 3) -> skew matrices (..., 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    z = np.zeros(w.shape[:-1])
    return np.stack(
        [
            np.stack([z, -w[..., 2], w[..., 1]], -1),
            np.stack([w[..., 2], z, -w[..., 0]], -1),
            np.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: w: (..., 3) axis-angle -> R (..., 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    th2 = np.sum(w * w, -1)[..., None, None]
    th = np.sqrt(th2)
    small = th2 < 1e-12
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / np.where(small, 1.0, th))
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / np.where(small, 1.0, th2))
    W = hat(w)
    return np.eye(3) + a * W + b * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """R: (..., 3, 3) -> axis-angle (..., 3), angle in [0, pi]; stable near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip(0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    th = np.arccos(cos)
    vee = 0.5 * np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    sin = np.sin(th)
    scale = np.where(th < 1e-6, 1.0 + th**2 / 6.0, th / np.where(sin < 1e-12, 1.0, sin))
    out = vee * scale[..., None]
    # Near pi the antisymmetric part vanishes: take the axis from the symmetric part instead.
    near_pi = th > np.pi - 1e-3
    if np.any(near_pi):
        Rp = R[near_pi]
        S = 0.5 * (Rp + np.swapaxes(Rp, -1, -2)) - np.eye(3) * cos[near_pi][:, None, None]
        diag = np.clip(np.diagonal(S, axis1=-2, axis2=-1), 0.0, None)
        k = np.argmax(diag, axis=-1)
        idx = np.arange(len(k))
        axis = S[idx, k, :] / np.sqrt(np.maximum(diag[idx, k], _EPS))[:, None]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        # Pick the sign consistent with the (small) antisymmetric part.
        sign = np.where(np.sum(axis * vee[near_pi], -1) < 0, -1.0, 1.0)
        out[near_pi] = axis * (sign * th[near_pi])[:, None]
    return out


def _so3_left_jacobian(w: np.ndarray) -> np.ndarray:
    th2 = np.sum(w * w, -1)[..., None, None]
    th = np.sqrt(th2)
    small = th2 < 1e-10
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / np.where(small, 1.0, th2))
    c = np.where(small, 1.0 / 6.0 - th2 / 120.0, (th - np.sin(th)) / np.where(small, 1.0, th2 * th))
    W = hat(w)
    return np.eye(3) + b * W + c * (W @ W)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """xi: (..., 6) = [ω, v] -> T (..., 4, 4), as ``gtsam.Pose3.Expmap``."""
    xi = np.asarray(xi, dtype=np.float64)
    w, v = xi[..., :3], xi[..., 3:]
    return make_pose(so3_exp(w), np.einsum("...ij,...j->...i", _so3_left_jacobian(w), v))


def se3_log(T: np.ndarray) -> np.ndarray:
    """T: (..., 4, 4) -> xi (..., 6) = [ω, v], as ``gtsam.Pose3.Logmap``."""
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[..., :3, :3])
    v = np.linalg.solve(_so3_left_jacobian(w), T[..., :3, 3:4])[..., 0]
    return np.concatenate([w, v], -1)


def adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint (..., 6, 6) of T (..., 4, 4) in GTSAM order [ω, v]: Exp(Ad_T ξ) = T Exp(ξ) T^-1."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    Ad = np.zeros(T.shape[:-2] + (6, 6))
    Ad[..., :3, :3] = R
    Ad[..., 3:, 3:] = R
    Ad[..., 3:, :3] = hat(T[..., :3, 3]) @ R
    return Ad


def bbox_corners(bbox_min: np.ndarray, bbox_size: np.ndarray) -> np.ndarray:
    """(8, 3) corners of an axis-aligned box given its min corner and size."""
    lo = np.asarray(bbox_min, dtype=np.float64)
    hi = lo + np.asarray(bbox_size, dtype=np.float64)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
