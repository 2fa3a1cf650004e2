"""The support policy: which solved objects are reported, by how many views saw them.

A lone detection (one view) that no other view confirms is most often a false positive: in the
demo, 11 of 30 fused objects were single outlier detections, some scoring 0.89. The default keeps
an object only when at least two views support it, unless its view group has fewer views (a
single-image scene keeps everything). ``min_views=1`` keeps every object.

Dropping happens after the solve: an object seen in one view constrains no relative camera pose,
so removing it leaves the other objects and the cameras where they are.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from eprogdr.errors import InputError
from sceneopt.scene import ObjectEstimate, SceneEstimate, SolverStep


@dataclass(frozen=True)
class SupportPolicy:
    """min_views: an object needs detections from at least this many views (capped at the size of
    its view group) to be kept."""

    min_views: int = 2

    def __post_init__(self) -> None:
        if isinstance(self.min_views, bool) or int(self.min_views) != self.min_views or self.min_views < 1:
            raise InputError(f"expected an integer >= 1, got {self.min_views!r}", field="min_views")


@dataclass(frozen=True)
class DroppedObject:
    """An object the policy left out: its label, the views supporting it and its score."""

    object_index: int
    obj_id: int
    n_views: int
    score: float


def object_views(obj: ObjectEstimate) -> int:
    return len({s.view_id for s in obj.support})


def apply_support_policy(
    estimate: SceneEstimate, policy: SupportPolicy
) -> tuple[SceneEstimate, tuple[DroppedObject, ...]]:
    """The estimate without the objects that lack support, and those objects (with a note each)."""
    keep, dropped = [], []
    for k, obj in enumerate(estimate.objects):
        group = estimate.view_groups[obj.view_group] if obj.view_group < len(estimate.view_groups) else ()
        need = min(policy.min_views, max(1, len(group)))
        n = object_views(obj)
        if n >= need:
            keep.append(k)
        else:
            dropped.append(DroppedObject(obj.object_index, obj.obj_id, n, obj.score))
    if not dropped:
        return estimate, ()
    history = tuple(
        SolverStep(s.iteration, s.error, tuple(s.T_world_obj[k] for k in keep), s.T_world_cam)
        for s in estimate.history
    )
    notes = tuple(
        f"object {d.object_index} (obj_id {d.obj_id}, score {d.score:.2f}) dropped: seen in {d.n_views} "
        f"view(s), the support policy needs {policy.min_views}"
        for d in dropped
    )
    out = dataclasses.replace(
        estimate,
        objects=tuple(estimate.objects[k] for k in keep),
        history=history,
        notes=estimate.notes + notes,
    )
    return out, tuple(dropped)
