"""Per-view agreement after the solve: does each view's own detection find the fused pose plausible?

For every detection of a solved object, the fused pose is mapped into the detection's camera,
``T_cam_obj = T_world_cam⁻¹ T_world_obj``, and tested against the detection's own mixture (the
components its factor uses, without the outlier component, which accepts anything): the smallest
squared Mahalanobis distance over the components and the object's symmetric copies
(``detection_mahalanobis``) must be within the χ²₆ quantile of ``SupportPolicy.level``. The test uses
the detection alone, never the other views, so a view that the others outvoted is not counted as
support. What the test decides is written into the estimate (``DetectionSupport.supports``,
``agreement``, ``own_score``; ``ObjectEstimate.fused``), see ``sceneopt.frontend.support`` for the rule.
"""

from __future__ import annotations

import dataclasses

from eprogdr.geometry import invert_pose
from sceneopt.frontend.reassociation import detection_mahalanobis
from sceneopt.frontend.support import SupportPolicy, UnfusedObject
from sceneopt.problem import SceneProblem
from sceneopt.scene import ObjectEstimate, SceneEstimate


def apply_support_policy(
    problem: SceneProblem, estimate: SceneEstimate, policy: SupportPolicy
) -> tuple[SceneEstimate, tuple[UnfusedObject, ...], int]:
    """The estimate with every detection tested against its object, the objects that are not fused,
    and the number of dissenting detections of fused objects (each keeps its own estimate)."""
    dets = {d.index: d for d in problem.detections}
    cams = {c.view_id: c.T_world_cam for c in estimate.cameras}
    bound = policy.threshold
    objects: list[ObjectEstimate] = []
    unfused: list[UnfusedObject] = []
    notes: list[str] = []
    dissents = 0
    for obj in estimate.objects:
        tested = []
        for s in obj.support:
            det = dets[s.detection_index]
            d2 = float("inf")
            if s.view_id in cams:
                T_cam_obj = invert_pose(cams[s.view_id]) @ obj.T_world_obj
                d2 = detection_mahalanobis(det, T_cam_obj, problem.symmetries[obj.obj_id])
            tested.append((s, det, d2, bool(d2 <= bound)))
        views = {s.view_id for s, *_ in tested}
        agreeing = {s.view_id for s, _, _, ok in tested if ok}
        fused = len(agreeing) >= policy.min_views
        support = []
        for s, det, d2, ok in tested:
            own = None
            if not fused:
                own = det.score  # not fused: exactly the single-view row
            elif not ok:
                own = policy.fallback_score_scale * det.score
            agreement = d2 if d2 < float("inf") else None
            support.append(dataclasses.replace(s, supports=ok, agreement=agreement, own_score=own))
        objects.append(dataclasses.replace(obj, support=tuple(support), fused=fused))
        dissent = sorted(views - agreeing)
        if not fused:
            unfused.append(UnfusedObject(obj.object_index, obj.obj_id, len(views), len(agreeing), obj.score))
            if len(views) > 1:
                notes.append(
                    f"object {obj.object_index} (obj_id {obj.obj_id}) not fused: {len(agreeing)} of its "
                    f"{len(views)} views support the solved pose (the policy needs {policy.min_views}); "
                    "every view keeps its own estimate"
                )
        elif dissent:
            dissents += len(dissent)
            d2s = ", ".join(f"{t[2]:.3g}" for t in tested if not t[3])
            notes.append(
                f"object {obj.object_index} (obj_id {obj.obj_id}): views {sorted(agreeing)} support the "
                f"fused pose; views {dissent} dissent (squared Mahalanobis {d2s} > {bound:.3g}) and keep "
                "their own estimate"
            )
    out = dataclasses.replace(estimate, objects=tuple(objects), notes=estimate.notes + tuple(notes))
    return out, tuple(unfused), dissents


def own_rows_count(estimate: SceneEstimate) -> int:
    """How many detections report their own single-view estimate."""
    return sum(1 for o in estimate.objects for s in o.support if s.keeps_own)
