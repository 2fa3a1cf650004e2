"""The two information terms of a candidate view for one object (nats).

- :func:`mode_separation`: how well a picture from the candidate tells the object's modes apart,
  from their rendered silhouettes (1 - IoU, averaged over mode pairs with weight p_a p_b);
- :func:`fisher_information` / :func:`covariance_gain`: the Fisher information of the object's
  box corners projected into the candidate (pixel noise σ), as the Cramér-Rao bound counts it, and
  the entropy it removes from the object's Gaussian: 0.5 log det(I + Σ J).
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.ndimage import binary_dilation

from eprogdr.geometry import invert_pose, projection_information
from eprogdr.render import render_depth
from sceneopt.nbv.visibility import scaled_camera

SIGMA_PX = 2.0
"""Pixel noise of one projected box corner: the simulator's error model (σ_px = 1.5) plus margin."""


def silhouettes(
    mesh: trimesh.Trimesh,
    T_world_obj: np.ndarray,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    scale: float = 0.25,
) -> np.ndarray:
    """(M, h, w) bool: the object's silhouette under each pose of T_world_obj (M, 4, 4), alone."""
    Ks, w, h = scaled_camera(K, width, height, scale)
    T_cw = invert_pose(np.asarray(T_world_cam, dtype=np.float64))
    return np.stack([render_depth(mesh, T_cw @ T, Ks, w, h) > 0 for T in np.asarray(T_world_obj)])


def mode_separation(masks: np.ndarray, posteriors: np.ndarray) -> float:
    """In [0, 1]: Σ_{a<b} p_a p_b d_ab / Σ_{a<b} p_a p_b over the modes' silhouettes masks (M, h, w),
    d_ab = (|A \\ dil(B)| + |B \\ dil(A)|) / |A ∪ B| with dil a one-pixel dilation: the part of
    either silhouette the other does not cover, with one pixel of slack so that rasterising the
    same outline twice (perspective, pixel centres) counts as alike. 0 where every pair looks
    alike (or nothing is seen), 1 where none overlaps. Silhouettes of poses related by a symmetry
    are identical, so the term is symmetry-aware by construction. One mode: 0."""
    p = np.asarray(posteriors, dtype=np.float64)
    M = len(p)
    if M < 2:
        return 0.0
    masks = np.asarray(masks, dtype=bool)
    grown = np.stack([binary_dilation(m, structure=np.ones((3, 3), dtype=bool)) for m in masks])
    flat = masks.reshape(M, -1).astype(np.float32)
    flat_grown = grown.reshape(M, -1).astype(np.float32)
    area = flat.sum(axis=1)
    covered = flat @ flat_grown.T  # [a, b]: pixels of A inside dil(B)
    uncovered = (area[:, None] - covered) + (area[None, :] - covered.T)
    union = area[:, None] + area[None, :] - flat @ flat.T
    dissim = np.where(union > 0, np.clip(uncovered / np.maximum(union, 1.0), 0.0, 1.0), 0.0)
    pp = np.outer(p, p)
    iu = np.triu_indices(M, 1)
    den = pp[iu].sum()
    return float((pp[iu] * dissim[iu]).sum() / den) if den > 0 else 0.0


def fisher_information(
    points: np.ndarray,
    T_world_obj: np.ndarray,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    sigma_px: float = SIGMA_PX,
) -> np.ndarray:
    """(6, 6) Fisher information of the projections of points (P, 3) (model frame, metres) w.r.t.
    the body-frame tangent ξ = [ω, v] of ``T_world_obj · Exp(ξ)`` (GTSAM's right convention, the one
    of ``ObjectEstimate.covariance``), under isotropic pixel noise ``sigma_px``: Σ_i J_iᵀ J_i / σ².
    Points behind the camera (or within 1 cm of its plane) contribute nothing."""
    T_co = invert_pose(np.asarray(T_world_cam, dtype=np.float64)) @ np.asarray(T_world_obj, dtype=np.float64)
    return projection_information(T_co, K, points, sigma_px, min_depth=0.01)


def resolution_covariance(diameter: float, fraction: float) -> np.ndarray:
    """(6, 6) the pose resolution the score cares about: translation σ = fraction · diameter, rotation
    σ = the angle that moves the object's rim (radius diameter / 2) by as much."""
    st = fraction * diameter
    sr = st / max(diameter / 2.0, 1e-9)
    return np.diag([sr**2] * 3 + [st**2] * 3)


def covariance_gain(
    covariance: np.ndarray, information: np.ndarray, floor: np.ndarray | None = None
) -> float:
    """Nats: the entropy a Gaussian of covariance Σ loses when a measurement of information J is added
    (Σ' = (Σ⁻¹ + J)⁻¹), measured at the resolution ``floor`` (a (6, 6) covariance F):
    0.5 [log det(Σ + F) - log det(Σ' + F)]. Without a floor this is 0.5 log det(I + Σ J), the
    Cramér-Rao form; with one, an object already known much finer than F gains ~0. 0 for J = 0."""
    S = np.asarray(covariance, dtype=np.float64)
    J = np.asarray(information, dtype=np.float64)
    if floor is None:
        sign, logdet = np.linalg.slogdet(np.eye(6) + S @ J)
        return 0.5 * float(logdet) if sign > 0 else 0.0
    s0, l0 = np.linalg.slogdet(S + floor)
    s1, l1 = np.linalg.slogdet(updated_covariance(S, J) + floor)
    return max(0.0, 0.5 * float(l0 - l1)) if s0 > 0 and s1 > 0 else 0.0


def updated_covariance(covariance: np.ndarray, information: np.ndarray) -> np.ndarray:
    """(6, 6) Σ' = (Σ⁻¹ + J)⁻¹ written as Σ (I + J Σ)⁻¹ (no inverse of a near-singular Σ)."""
    S = np.asarray(covariance, dtype=np.float64)
    out = S @ np.linalg.inv(np.eye(6) + np.asarray(information, dtype=np.float64) @ S)
    return 0.5 * (out + out.T)
