"""Symmetry-aware distances between object poses (CosyPose, ``sceneopt.md`` §1.2).

With p_i the model's 8 bounding-box corners and S its symmetry set,
S* = argmin_S mean_i ‖T₁ S p_i − T₂ p_i‖² and d = mean_i ‖T₁ S* p_i − T₂ p_i‖ (metres).

S* is chosen from the corners' moments instead of moving every corner by every symmetry: with
M = mean_i p_i p_iᵀ, c̄ = mean_i p_i, A = R₁ R_S − R₂ and b = R₁ t_S + t₁ − t₂,
mean_i ‖A p_i + b‖² = 2 tr M − 2 tr(R_S M R₂ᵀR₁) + ‖b‖² + 2 bᵀA c̄, which expands into
(N, 9) x (9, S) and (N, 3) x (3, S) products; the P corners are moved only for S*. This is the
bottleneck of RANSAC and association (thousands of pose pairs x symmetries), hence hand-written
rather than one generic einsum over (N, S, P, 3).
"""

from __future__ import annotations

import numpy as np


def _nearest_copy(
    T1: np.ndarray, T2: np.ndarray, corners: np.ndarray, symmetries: np.ndarray
) -> np.ndarray:
    """argmin_S mean_i ‖T1 S p_i − T2 p_i‖² from the corner moments. T1, T2: (N, 4, 4) -> (N,)."""
    R1, t1, R2, t2 = T1[:, :3, :3], T1[:, :3, 3], T2[:, :3, :3], T2[:, :3, 3]
    Rs, ts = symmetries[:, :3, :3], symmetries[:, :3, 3]
    c = corners.mean(0)
    M = corners.T @ corners / len(corners)
    Q = np.swapaxes(R2, -1, -2) @ R1  # (N, 3, 3)
    delta = t1 - t2
    u = np.einsum("nji,nj->ni", R1, delta)  # R1ᵀ δ
    w = np.einsum("nji,j->ni", Q, c)  # Qᵀ c̄ = R1ᵀ R2 c̄
    G = (Rs @ M).reshape(len(Rs), 9)  # (S, 9)
    Rc = Rs @ c  # (S, 3)
    # Terms that do not depend on S are dropped: only the argmin is needed.
    sq = (
        -2.0 * np.swapaxes(Q, -1, -2).reshape(-1, 9) @ G.T
        + 2.0 * (u - w) @ ts.T
        + 2.0 * u @ Rc.T
        + (np.sum(ts * ts, -1) + 2.0 * np.sum(ts * Rc, -1))[None]
    )
    return np.argmin(sq, axis=1)


def symmetric_distance(
    T1: np.ndarray, T2: np.ndarray, corners: np.ndarray, symmetries: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric mean corner distance between poses of one object.

    T1, T2: (..., 4, 4), broadcastable; corners: (P, 3); symmetries: (S, 4, 4), identity included.
    Returns (distance (...,) metres, index of the best symmetry S* (...,)), such that
    ``T1 @ symmetries[S*]`` is the copy of T1 closest to T2.
    """
    T1, T2 = np.broadcast_arrays(np.asarray(T1, dtype=np.float64), np.asarray(T2, dtype=np.float64))
    shape = T1.shape[:-2]
    T1, T2 = T1.reshape(-1, 4, 4), T2.reshape(-1, 4, 4)
    corners = np.asarray(corners, dtype=np.float64)
    symmetries = np.asarray(symmetries, dtype=np.float64)
    if symmetries.shape[0] == 1:
        best = np.zeros(T1.shape[0], dtype=np.int64)
    else:
        best = _nearest_copy(T1, T2, corners, symmetries)
    S = symmetries[best]
    A = T1[:, :3, :3] @ S[:, :3, :3] - T2[:, :3, :3]  # (N, 3, 3)
    b = np.einsum("nij,nj->ni", T1[:, :3, :3], S[:, :3, 3]) + T1[:, :3, 3] - T2[:, :3, 3]
    diff = corners @ np.swapaxes(A, -1, -2) + b[:, None, :]  # (N, P, 3)
    d = np.linalg.norm(diff, axis=-1).mean(-1)
    return d.reshape(shape), best.reshape(shape)
