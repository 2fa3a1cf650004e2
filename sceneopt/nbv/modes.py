"""The competing discrete modes of each fused object, in the world frame, with their posteriors.

Each detection supporting an object carries mixture components (``SceneDetection.components``,
``T_cam_obj`` in its view, with the weights its own distribution gives them). Mapped to the world
with the view's solved camera, components of different detections that are the same pose up to a
symmetry are one mode.

A mode's posterior is that of the object's **most decisive view**: the detection whose own weights
over the modes have the lowest entropy. Not the product over the views, nor the posteriors at the
solution: views that cannot tell two modes apart fail for the same reason (the modes look alike
from similar directions), so their slight preferences are not independent evidence — multiplied,
five views at 0.6 : 0.4 would make a wrong mode sure, and the solution's posteriors follow the fused
pose, wherever the views pushed it. One view that shows the telling detail settles the mode; until
one does, the object stays ambiguous and a view that separates its modes is worth taking.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from sceneopt.frontend.symmetric_distance import symmetric_distance
from sceneopt.problem import SceneProblem
from sceneopt.scene import ObjectEstimate, SceneEstimate

MERGE_FRACTION = 0.1
"""Two hypotheses closer than this fraction of the object's diameter (symmetric mean corner
distance, BOP's MSSD threshold) are one mode."""


@dataclass(frozen=True, eq=False)
class ObjectModes:
    """The modes of one object: poses (M, 4, 4) T_world_obj, posteriors (M,) summing to one.

    The mode holding the fused pose is represented by the fused pose itself."""

    object_index: int
    obj_id: int
    poses: np.ndarray
    posteriors: np.ndarray

    @property
    def entropy(self) -> float:
        """Shannon entropy of the mode posterior, nats (0 for one mode)."""
        p = self.posteriors[self.posteriors > 0]
        return float(-(p * np.log(p)).sum())


def object_modes(
    obj: ObjectEstimate,
    problem: SceneProblem,
    T_world_cam: Mapping[int, np.ndarray],
    symmetries: np.ndarray,
    corners: np.ndarray,
    diameter: float,
) -> ObjectModes:
    """The merged modes of ``obj`` (see the module docstring); symmetries (S, 4, 4), corners (8, 3)."""
    by_index = {d.index: d for d in problem.detections}
    poses, weights, owner = [np.asarray(obj.T_world_obj, dtype=np.float64)], [0.0], [-1]
    for n, s in enumerate(obj.support):
        det = by_index.get(s.detection_index)
        T_wc = T_world_cam.get(s.view_id)
        if det is None or T_wc is None:
            continue
        for comp in det.components:
            if comp.weight > 1e-6:
                poses.append(T_wc @ comp.T_cam_obj)
                weights.append(float(comp.weight))
                owner.append(n)
    P = np.stack(poses)
    w = np.asarray(weights)
    # Greedy merging: the fused pose first, then the rest by decreasing weight; a hypothesis joins
    # the first kept mode within MERGE_FRACTION of the diameter (symmetry-aware).
    order = [0, *(np.argsort(-w[1:]) + 1)]
    keep: list[int] = []
    mode_of = np.zeros(len(P), dtype=int)
    tol = MERGE_FRACTION * diameter
    for i in order:
        if keep:
            d, _ = symmetric_distance(P[keep], P[i][None], corners, symmetries)
            j = int(np.argmin(d))
            if d[j] < tol:
                mode_of[i] = j
                continue
        keep.append(i)
        mode_of[i] = len(keep) - 1
    # Each view's own distribution over the modes; the object's is its most decisive view's.
    best, best_h = None, np.inf
    for n in sorted(set(owner) - {-1}):
        m = np.zeros(len(keep))
        for i in np.flatnonzero(np.asarray(owner) == n):
            m[mode_of[i]] += w[i]
        m /= m.sum()
        p = m[m > 0]
        h = float(-(p * np.log(p)).sum())
        if h < best_h:
            best, best_h = m, h
    if best is None:  # no detection with components (e.g. an object without support): one sure mode
        best = np.zeros(len(keep))
        best[0] = 1.0
    return ObjectModes(obj.object_index, obj.obj_id, P[keep], best)


def scene_modes(
    estimate: SceneEstimate,
    problem: SceneProblem,
    T_world_cam: Mapping[int, np.ndarray],
    symmetries: Mapping[int, np.ndarray],
    corners: Mapping[int, np.ndarray],
    diameters: Mapping[int, float],
) -> list[ObjectModes]:
    """:func:`object_modes` for every object of ``estimate`` (same order)."""
    return [
        object_modes(o, problem, T_world_cam, symmetries[o.obj_id], corners[o.obj_id], diameters[o.obj_id])
        for o in estimate.objects
    ]
