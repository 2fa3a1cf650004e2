"""GDRNPP's fast depth refinement of a pose's translation, carried onto a whole pose distribution.

Per iteration (GDRNPP ``process_depth_refine``; 2 iterations, threshold 0.8): render the object's depth
D_r at the current pose through the crop camera K' (R × R), resample the sensor depth D_s to the same
grid, weight pixels by a = ‖X̂‖ · mask_prob · [D_r > 0] · [D_s > 0], take Δz = median(D_s − D_r) over the
pixels with a > 0.8 · max a, and move t along the ray of the a-weighted mean pixel: t ← t + ρ · Δz with
ρ = K'⁻¹(ū, v̄, 1), ρ_z = 1. The rotation is unchanged.

Neither reference applies it to samples; here the same Δt moves every sample, which translates the
distribution: log-densities and the right-perturbation covariance are unchanged.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from eprogdr.data.crop import CropBox, crop_image, crop_intrinsics
from eprogdr.distribution import PoseDistribution
from eprogdr.render import render_depth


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
) -> np.ndarray:
    """Δt (3,) metres to add to T_cam_obj's translation (zeros when the depth gives no overlap).

    depth (H, W) metres (0 = none); xyz_m (3, R, R) predicted object coordinates; mask_prob (R, R).
    """
    K_crop = crop_intrinsics(K, crop, res)
    D_s = crop_image(depth.astype(np.float32), crop, res, cv2.INTER_NEAREST)
    base = np.linalg.norm(xyz_m, axis=0) * mask_prob
    T = np.array(T_cam_obj, dtype=np.float64)
    total = np.zeros(3)
    for _ in range(iterations):
        D_r = render_depth(mesh, T, K_crop, res, res)
        a = base * (D_r > 0) * (D_s > 0)
        if not a.max() > 0:
            break
        a = a / a.sum()
        sel = a > threshold * a.max()
        dz = float(np.median((D_s - D_r)[sel]))
        vs, us = np.mgrid[0:res, 0:res]
        ray = np.linalg.solve(K_crop, np.array([(a * us).sum(), (a * vs).sum(), 1.0]))
        step = ray / ray[2] * dz
        T[:3, 3] += step
        total += step
    return total


def translate_distribution(dist: PoseDistribution, dt: np.ndarray) -> PoseDistribution:
    """The distribution moved by dt (3,) metres in the camera frame (mode and every sample)."""
    mode = dist.mode.copy()
    mode[:3, 3] += dt
    samples = dist.samples.copy()
    samples[:, :3, 3] += dt.astype(samples.dtype)
    return dataclasses.replace(dist, mode=mode, samples=samples)
