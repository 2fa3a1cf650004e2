"""GDRNPP's fast depth refinement of a pose's translation, carried onto a whole pose distribution.

Per iteration (GDRNPP ``process_depth_refine``; 2 iterations, threshold 0.8): render the object's depth
D_r at the current pose through the crop camera K' (R × R), resample the sensor depth D_s to the same
grid, weight pixels by a = ‖X̂‖ · mask_prob · [D_r > 0] · [D_s > 0], take Δz = median(D_s − D_r) over the
pixels with a > 0.8 · max a, and move t along the ray of the a-weighted mean pixel: t ← t + ρ · Δz with
ρ = K'⁻¹(ū, v̄, 1), ρ_z = 1. The rotation is unchanged.

It also says how well it measured: σ = 1.4826 · MAD(D_s − D_r) over the selected pixels of the last
iteration (floored by ``sigma_min``) — sensor noise where the predicted rotation is right, the surface
mismatch where it is not. The estimator turns (t + Δt, σ) into a ``DepthPrior`` of the pose
distribution (``eprogdr.pnp.distribution``), so its samples are conditioned on the depth image rather
than moved with the mode: neither reference carries the refinement onto samples, and moving them
rigidly keeps the monocular spread of metres along the ray.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from eprogdr.data.crop import CropBox, crop_image, crop_intrinsics
from eprogdr.render import render_depth


@dataclass(frozen=True)
class DepthRefinement:
    """dt (3,) metres to add to the pose's translation; sigma: metres, the measurement's standard
    deviation along the optical axis (``inf`` when the depth image gave no overlap)."""

    dt: np.ndarray
    sigma: float


def depth_refine_translation(
    T_cam_obj: np.ndarray,
    mesh,
    depth: np.ndarray,
    K: np.ndarray,
    crop: CropBox,
    xyz_m: np.ndarray,
    mask_prob: np.ndarray,
    *,
    res: int,
    iterations: int = 2,
    threshold: float = 0.8,
    sigma_min: float = 0.005,
) -> DepthRefinement:
    """The refinement of T_cam_obj's translation (Δt zero and σ inf when the depth gives no overlap).

    depth (H, W) metres (0 = none); xyz_m (3, R, R) predicted object coordinates; mask_prob (R, R).
    """
    K_crop = crop_intrinsics(K, crop, res)
    D_s = crop_image(depth.astype(np.float32), crop, res, cv2.INTER_NEAREST)
    base = np.linalg.norm(xyz_m, axis=0) * mask_prob
    T = np.array(T_cam_obj, dtype=np.float64)
    total = np.zeros(3)
    sigma = np.inf
    for _ in range(iterations):
        D_r = render_depth(mesh, T, K_crop, res, res)
        a = base * (D_r > 0) * (D_s > 0)
        if not a.max() > 0:
            break
        a = a / a.sum()
        sel = a > threshold * a.max()
        residual = (D_s - D_r)[sel]
        dz = float(np.median(residual))
        sigma = max(sigma_min, 1.4826 * float(np.median(np.abs(residual - dz))))
        vs, us = np.mgrid[0:res, 0:res]
        ray = np.linalg.solve(K_crop, np.array([(a * us).sum(), (a * vs).sum(), 1.0]))
        step = ray / ray[2] * dz
        T[:3, 3] += step
        total += step
    return DepthRefinement(total, sigma)
