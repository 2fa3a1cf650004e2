"""Re-align mixture components to the symmetry copy nearest the current estimate.

A component (Z, Σ) of a symmetric object stands for all its copies (Z S, Ad_{S⁻¹} Σ Ad_{S⁻¹}ᵀ).
At each evaluation we keep the copy whose corners are nearest (CosyPose's S* criterion: Labbé et
al., ECCV 2020; ``eprogdr.geometry.nearest_symmetry``) to the current object pose seen from the
current camera; this is a max-mixture over the symmetric copies. Whitening follows:
r = R η = (R Ad_S) ξ'.
"""

from __future__ import annotations

import numpy as np

from eprogdr.geometry import adjoint, invert_pose, nearest_symmetry


def align_to_symmetry(
    T_world_cam: np.ndarray,
    T_world_obj: np.ndarray,
    Z: np.ndarray,
    sqrt_info: np.ndarray,
    symmetries: np.ndarray,
    corners: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """T_world_cam, T_world_obj: (N, 4, 4); Z: (N, K, 4, 4); sqrt_info: (N, K, 6, 6);
    symmetries: (S, 4, 4) of one object; corners: (P, 3). Returns the aligned (Z, sqrt_info)."""
    if symmetries.shape[0] <= 1:
        return Z, sqrt_info
    T_obj_cam = invert_pose(invert_pose(T_world_cam) @ T_world_obj)
    best = nearest_symmetry(T_obj_cam[:, None] @ Z, symmetries, corners)  # (N, K)
    S = symmetries[best]
    return Z @ S, sqrt_info @ adjoint(S)
