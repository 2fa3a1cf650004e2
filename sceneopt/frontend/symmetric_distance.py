"""Symmetry-aware distances between object poses (CosyPose: Labbé et al., ECCV 2020).

With p_i the model's 8 bounding-box corners and S its symmetry set,
S* = argmin_S mean_i ‖T₁ S p_i − T₂ p_i‖² and d = mean_i ‖T₁ S* p_i − T₂ p_i‖ (metres).

S* comes from ``eprogdr.geometry.nearest_symmetry`` on M = T₂⁻¹ T₁ (the same argmin, since T₂ is
rigid), which expands the squared distance into one (N, 12) x (12, S) product; the P corners are
moved only for S*. This is the bottleneck of RANSAC and association (thousands of pose pairs x
symmetries).
"""

from __future__ import annotations

import numpy as np

from eprogdr.geometry import invert_pose, nearest_symmetry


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
        best = nearest_symmetry(invert_pose(T2) @ T1, symmetries, corners)
    S = symmetries[best]
    A = T1[:, :3, :3] @ S[:, :3, :3] - T2[:, :3, :3]  # (N, 3, 3)
    b = np.einsum("nij,nj->ni", T1[:, :3, :3], S[:, :3, 3]) + T1[:, :3, 3] - T2[:, :3, 3]
    diff = corners @ np.swapaxes(A, -1, -2) + b[:, None, :]  # (N, P, 3)
    d = np.linalg.norm(diff, axis=-1).mean(-1)
    return d.reshape(shape), best.reshape(shape)
