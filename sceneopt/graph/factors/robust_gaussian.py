"""Single-Gaussian factors: one component as a BetweenFactorPose3, optionally with a Cauchy kernel.

``robust_gaussian_factor`` is the CosyPose-like baseline (top component + Cauchy); the exact
hybrid solver reuses ``component_factor`` without a kernel to refine with its chosen modes.
A fixed camera C turns Log(Z⁻¹ C⁻¹ O) into the prior Log((C Z)⁻¹ O) on the object: the same error.
"""

from __future__ import annotations

import gtsam
import numpy as np

from sceneopt.graph.factors.mixture_model import DetectionMixture


def top_component(mixture: DetectionMixture) -> int:
    """Index of the heaviest non-outlier component (the outlier is last)."""
    n = mixture.num_components - 1 if mixture.num_components > 1 else 1
    return int(np.argmax(mixture.weights[:n]))


def component_factor(
    mixture: DetectionMixture,
    k: int,
    obj_key: int,
    cam_key: int | None = None,
    T_world_cam: np.ndarray | None = None,
    cauchy_k: float | None = None,
) -> gtsam.NoiseModelFactor:
    """Component ``k`` as BetweenFactorPose3(cam, obj, Z_k, Σ_k) (or a PriorFactorPose3 on the
    object when the camera is fixed), with a Cauchy kernel of width ``cauchy_k`` (whitened units)."""
    if (cam_key is None) == (T_world_cam is None):
        raise ValueError("give exactly one of cam_key (camera variable) or T_world_cam (fixed camera)")
    # Information form: the (symmetry-aligned) sqrt_info need not be triangular, which gtsam's
    # log-determinant (used by hybrid normalisation) assumes of a SqrtInformation matrix.
    R = mixture.sqrt_info[k]
    noise = gtsam.noiseModel.Gaussian.Information(R.T @ R)
    if cauchy_k is not None:
        kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(float(cauchy_k))
        noise = gtsam.noiseModel.Robust.Create(kernel, noise)
    if T_world_cam is None:
        return gtsam.BetweenFactorPose3(cam_key, obj_key, gtsam.Pose3(mixture.Z[k]), noise)
    return gtsam.PriorFactorPose3(obj_key, gtsam.Pose3(np.asarray(T_world_cam) @ mixture.Z[k]), noise)


def robust_gaussian_factor(
    mixture: DetectionMixture,
    obj_key: int,
    cam_key: int | None = None,
    T_world_cam: np.ndarray | None = None,
    cauchy_k: float = 2.0,
) -> gtsam.NoiseModelFactor:
    """The top component with a Cauchy kernel (the baseline the mixtures are measured against)."""
    return component_factor(mixture, top_component(mixture), obj_key, cam_key, T_world_cam, cauchy_k)
