"""The input of the multi-view solver: views, detections as mixtures, object hypotheses.

A :class:`SceneProblem` is what association/initialisation (``sceneopt.frontend.association``,
``sceneopt.frontend.ransac``) hands to the solver (``sceneopt.graph.solver``). Poses in metres; every
covariance is of ``ξ = [ω, v]`` in GTSAM's right convention ``T · Exp(ξ)``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from eprogdr.distribution import PoseDistribution
from eprogdr.errors import InputError


@dataclass(frozen=True, eq=False)
class MixtureComponent:
    """One Gaussian component of a detection's pose likelihood.

    T_cam_obj: (4, 4) component mean. covariance: (6, 6) SPD, tangent at ``T_cam_obj``.
    weight: posterior mass of the component, > 0.
    """

    T_cam_obj: np.ndarray
    covariance: np.ndarray
    weight: float


@dataclass(frozen=True, eq=False)
class SceneDetection:
    """One detection (an object instance in one view) compressed to mixture components: the
    problem side of a detection (the detector's 2D box is ``eprogdr.bop.Detection``, and its pose
    distribution ``eprogdr.distribution.DetectionDistribution``).

    ``index`` is the detection's id, unique within its scene (``SceneProblem`` checks this);
    ``ObjectHypothesis.detections`` and ``DetectionSupport.detection_index`` refer to it, never to a
    position in a list (detections may arrive in any order and numbering, e.g. view by view).

    ``components`` are sorted by decreasing weight; together with ``outlier_weight`` their
    weights sum to one. The outlier component is a broad Gaussian (``outlier_covariance``)
    centred on the top component, so a wrong detection cannot drag an object.
    ``distribution`` keeps the source samples (for visualization); it may be None.
    """

    index: int
    view_id: int
    obj_id: int
    score: float
    components: tuple[MixtureComponent, ...]
    outlier_weight: float
    outlier_covariance: np.ndarray
    distribution: PoseDistribution | None = None

    @property
    def own_estimate(self) -> np.ndarray:
        """(4, 4) the detection's single-view estimate: its distribution's mode (the top component
        when no distribution is kept)."""
        if self.distribution is not None:
            return np.asarray(self.distribution.mode, dtype=np.float64)
        return np.asarray(self.components[0].T_cam_obj, dtype=np.float64)

    def __post_init__(self) -> None:
        if not self.components:
            raise InputError(
                f"detection {self.index} (view {self.view_id}): expected at least one mixture component",
                field="components",
            )


@dataclass(frozen=True, eq=False)
class View:
    """One camera/image of the scene.

    K: (3, 3). ``T_world_cam_prior``: (4, 4) or None (unknown camera).
    ``prior_covariance``: (6, 6) of the prior, or None for a known (fixed) camera when a prior is given.
    """

    view_id: int
    K: np.ndarray
    width: int
    height: int
    T_world_cam_prior: np.ndarray | None = None
    prior_covariance: np.ndarray | None = None
    image_path: Path | None = None


@dataclass(frozen=True, eq=False)
class ObjectHypothesis:
    """A physical object instance: its label, supporting detections and initial pose."""

    obj_id: int
    detections: tuple[int, ...]
    T_world_obj_init: np.ndarray


@dataclass(frozen=True, eq=False)
class SceneProblem:
    """Everything the solver needs for one static scene.

    ``T_world_cam_init``: initial camera poses by view id (known cameras: their priors).
    ``view_groups``: connected groups of view ids; each group gets its own gauge when
    cameras are unknown. ``symmetries[obj_id]``: (S, 4, 4) symmetry transforms, identity first.
    ``corners[obj_id]``: (8, 3) model-frame bounding-box corners (for symmetric distances).
    """

    scene_id: int
    views: tuple[View, ...]
    detections: tuple[SceneDetection, ...]
    objects: tuple[ObjectHypothesis, ...]
    T_world_cam_init: Mapping[int, np.ndarray]
    view_groups: tuple[tuple[int, ...], ...]
    symmetries: Mapping[int, np.ndarray] = field(default_factory=dict)
    corners: Mapping[int, np.ndarray] = field(default_factory=dict)
    cameras_known: bool = True
