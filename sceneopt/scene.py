"""The output of the multi-view solver: a typed scene estimate (metres, GTSAM tangent convention)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DetectionSupport:
    """A detection supporting an object, with the posterior of each of its components at the
    solution (same order as ``SceneDetection.components``; the last entry is the outlier component).
    ``selected_component``: the component the solver used (max-sum/max: the active k* at the
    solution; hybrid: the discrete MAP mode; robust-gaussian: the top component); -1 if unknown.

    After the support policy (``sceneopt.frontend.agreement``): ``supports`` says whether the fused
    pose, mapped into this view, is plausible under the detection's own distribution;
    ``agreement`` is that test's squared Mahalanobis distance (None: not tested); ``own_score`` is
    the score of the detection's own single-view row where this view keeps its own estimate (a
    dissenting view of a fused object, or any view of an object that is not fused), None where the
    view reports the fused pose."""

    detection_index: int
    view_id: int
    component_posteriors: tuple[float, ...]
    selected_component: int = -1
    supports: bool = True
    agreement: float | None = None
    own_score: float | None = None

    @property
    def keeps_own(self) -> bool:
        """This view reports the detection's own single-view estimate, not the fused pose."""
        return self.own_score is not None


@dataclass(frozen=True, eq=False)
class ObjectEstimate:
    """T_world_obj: (4, 4); covariance: (6, 6) from gtsam.Marginals (None if not computable).

    fused: the support policy reports this pose (in the views that support it and in the views of
    its group that did not detect it); False: fewer views than the policy needs support it, and
    every detection keeps its own single-view estimate (``DetectionSupport.own_score``)."""

    object_index: int
    obj_id: int
    T_world_obj: np.ndarray
    covariance: np.ndarray | None
    score: float
    support: tuple[DetectionSupport, ...]
    view_group: int = 0
    fused: bool = True

    @property
    def supporting_views(self) -> tuple[int, ...]:
        """Views whose detection finds the fused pose plausible (sorted)."""
        return tuple(sorted({s.view_id for s in self.support if s.supports}))

    @property
    def dissenting_views(self) -> tuple[int, ...]:
        """Views whose detection does not (sorted)."""
        return tuple(sorted({s.view_id for s in self.support if not s.supports}))


@dataclass(frozen=True, eq=False)
class CameraEstimate:
    """T_world_cam: (4, 4); covariance: (6, 6), or None for a fixed (known) camera."""

    view_id: int
    T_world_cam: np.ndarray
    covariance: np.ndarray | None
    view_group: int = 0


@dataclass(frozen=True)
class SolverStep:
    """A snapshot of the state during optimization (for the rerun timeline).

    ``T_world_obj[k]`` is the pose of ``SceneEstimate.objects[k]``; ``T_world_cam`` pairs view ids with poses.
    """

    iteration: int
    error: float
    T_world_obj: tuple[np.ndarray, ...]
    T_world_cam: tuple[tuple[int, np.ndarray], ...]


@dataclass(frozen=True, eq=False)
class SceneEstimate:
    """The fused scene: objects, cameras, what was skipped and how the solve went.

    ``history`` holds the initial state (iteration 0) and the optimized state at least.
    ``skipped_views``: views without detections. ``view_groups``: view ids of each gauge group.
    ``notes``: why something is missing (e.g. a covariance gtsam.Marginals could not compute).
    """

    scene_id: int
    method: str
    objects: tuple[ObjectEstimate, ...]
    cameras: tuple[CameraEstimate, ...]
    view_groups: tuple[tuple[int, ...], ...]
    skipped_views: tuple[int, ...] = ()
    history: tuple[SolverStep, ...] = ()
    final_error: float = float("nan")
    notes: tuple[str, ...] = ()
