"""Which unknown cameras the solve placed with consistent support, and the floor for those it did not.

RANSAC links two views when three object-candidate pairs vote for one relative pose, but the
solve then moves every free camera of a view group together, and chained or re-associated views
can end up where few of their own detections agree with the objects the other views fused. A
camera that no longer has ``RansacOptions.min_inliers`` detections whose own components lie within
the RANSAC inlier gate of their fused object (mapped into that camera) is not placed: its fused
poses would be those of a wrongly placed camera, which the per-view agreement test cannot catch
when the detections' distributions are broad (RGB only: every pose within ~0.4 m is "plausible").
Such a view leaves its group and becomes a view group of its own (``detach_views``): its
detections keep their single-view rows, which by construction is never worse than single view.
Known cameras and cameras with a prior are placed by the user and are never tested.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from eprogdr.geometry import invert_pose
from sceneopt.frontend.association import component_poses, component_sigmas
from sceneopt.frontend.ransac import RansacOptions, match_gates
from sceneopt.frontend.symmetric_distance import symmetric_distance
from sceneopt.problem import ObjectHypothesis, SceneProblem
from sceneopt.scene import SceneEstimate


def confirmed_detections(
    problem: SceneProblem, estimate: SceneEstimate, options: RansacOptions
) -> dict[int, int]:
    """view_id -> how many of its detections confirm the camera: assigned to an object that another
    view also sees, with a component within the RANSAC gate of the object's solved pose (symmetric
    mean corner distance, the same test as a RANSAC inlier)."""
    dets = {d.index: d for d in problem.detections}
    cams = {c.view_id: c.T_world_cam for c in estimate.cameras}
    out = {v.view_id: 0 for v in problem.views}
    for obj in estimate.objects:
        views = {s.view_id for s in obj.support}
        if len(views) < 2:
            continue
        for s in obj.support:
            if s.view_id not in cams:
                continue
            det = dets[s.detection_index]
            T = invert_pose(cams[s.view_id]) @ obj.T_world_obj
            P = component_poses(det)
            d, _ = symmetric_distance(
                P, np.broadcast_to(T, P.shape), problem.corners[det.obj_id], problem.symmetries[det.obj_id]
            )
            sig = component_sigmas(det, problem.corners[det.obj_id])
            if np.any(d <= match_gates(sig, np.zeros_like(sig), options)):
                out[s.view_id] += 1
    return out


def unplaced_views(problem: SceneProblem, estimate: SceneEstimate, options: RansacOptions) -> tuple[int, ...]:
    """Free cameras of multi-view groups that fewer than ``options.min_inliers`` detections confirm."""
    if problem.cameras_known:
        return ()
    free = {v.view_id for v in problem.views if v.T_world_cam_prior is None}
    counts = confirmed_detections(problem, estimate, options)
    return tuple(
        sorted(
            v
            for g in estimate.view_groups
            if len(g) > 1
            for v in g
            if v in free and counts.get(v, 0) < options.min_inliers
        )
    )


def detach_views(problem: SceneProblem, estimate: SceneEstimate, views: Sequence[int]) -> SceneProblem:
    """The problem with each of ``views`` in a view group of its own, every one of its detections an
    object of its own (started at its top component under the solved camera), and the solved
    cameras as the initial ones. The other groups keep their order, so their first view (the
    gauge) stays where the solve put it."""
    gone = set(views)
    cams = {c.view_id: c.T_world_cam for c in estimate.cameras}
    T_init = {**dict(problem.T_world_cam_init), **cams}
    objects: list[ObjectHypothesis] = []
    for obj in estimate.objects:
        keep = tuple(sorted(s.detection_index for s in obj.support if s.view_id not in gone))
        if keep:
            objects.append(ObjectHypothesis(obj.obj_id, keep, obj.T_world_obj))
    for d in problem.detections:
        if d.view_id in gone:
            objects.append(
                ObjectHypothesis(d.obj_id, (d.index,), T_init[d.view_id] @ d.components[0].T_cam_obj)
            )
    objects.sort(key=lambda o: o.detections[0])
    groups = [tuple(v for v in g if v not in gone) for g in problem.view_groups]
    groups = [g for g in groups if g] + [(v,) for v in sorted(gone)]
    groups.sort(key=lambda g: min(g))
    return dataclasses.replace(
        problem, objects=tuple(objects), view_groups=tuple(groups), T_world_cam_init=T_init
    )
