"""Max-sum-mixture factor (Pfeifer et al., RA-L 2021): the exact mixture NLL as a gtsam.CustomFactor."""

from __future__ import annotations

import gtsam
import numpy as np

from sceneopt.graph.factors.custom_mixture import mixture_custom_factor
from sceneopt.graph.factors.mixture_model import DetectionMixture


def max_sum_factor(
    mixture: DetectionMixture,
    obj_key: int,
    cam_key: int | None = None,
    T_world_cam: np.ndarray | None = None,
    symmetries: np.ndarray | None = None,
    corners: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """Max-sum-mixture factor between camera ``cam_key`` (or the fixed ``T_world_cam`` (4, 4)) and
    object ``obj_key`` (symmetry-aligned when ``symmetries``/``corners`` are given); 7 residuals,
    unit noise."""
    return mixture_custom_factor("max-sum", mixture, obj_key, cam_key, T_world_cam, symmetries, corners)
