"""Max-mixture factor (Olson & Agarwal) as a gtsam.CustomFactor: only the best component is active."""

from __future__ import annotations

import gtsam
import numpy as np

from sceneopt.graph.factors.custom_mixture import mixture_custom_factor
from sceneopt.graph.factors.mixture_model import DetectionMixture


def max_mixture_factor(
    mixture: DetectionMixture,
    obj_key: int,
    cam_key: int | None = None,
    T_world_cam: np.ndarray | None = None,
    symmetries: np.ndarray | None = None,
    corners: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """Max-mixture factor between camera ``cam_key`` (or the fixed ``T_world_cam`` (4, 4)) and
    object ``obj_key`` (symmetry-aligned when ``symmetries``/``corners`` are given); 7 residuals
    (the last is constant in x), unit noise."""
    return mixture_custom_factor("max", mixture, obj_key, cam_key, T_world_cam, symmetries, corners)
