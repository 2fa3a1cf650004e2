"""Re-association after a solve: detach detections that disagree with their object, attach lone ones.

At the solution, a detection whose outlier component dominates its posterior, or whose best
component is far from its object in Mahalanobis distance, is detached (it becomes an object of its
own); a single-detection object that agrees with a solved object of its label (in a view that
object does not use) joins it. ``sceneopt.pipeline`` solves again when anything changed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from eprogdr.geometry import adjoint, invert_pose, se3_log
from sceneopt.frontend.association import associate_known_cameras, component_poses
from sceneopt.frontend.options import PipelineOptions
from sceneopt.frontend.symmetric_distance import symmetric_distance
from sceneopt.problem import ObjectHypothesis, SceneDetection, SceneProblem
from sceneopt.scene import SceneEstimate


def detection_mahalanobis(det: SceneDetection, T_cam_obj: np.ndarray, symmetries: np.ndarray) -> float:
    """Smallest squared Mahalanobis distance of ``T_cam_obj`` to any component (or symmetric copy)."""
    Z = np.einsum("cij,sjk->csik", component_poses(det), symmetries)  # (C, S, 4, 4)
    e = se3_log(invert_pose(Z) @ T_cam_obj)  # (C, S, 6)
    Ad = adjoint(invert_pose(symmetries))  # (S, 6, 6): covariance of the copy Z S
    covs = np.stack([c.covariance for c in det.components])  # (C, 6, 6)
    cov_s = np.einsum("sij,cjk,slk->csil", Ad, covs, Ad)
    m = np.einsum("csi,csi->cs", e, np.linalg.solve(cov_s, e[..., None])[..., 0])
    return float(m.min())


def _flagged(
    det: SceneDetection,
    posteriors: Sequence[float],
    T_cam_obj: np.ndarray,
    symmetries: np.ndarray,
    options: PipelineOptions,
) -> bool:
    out_post = posteriors[-1] if len(posteriors) else 0.0
    if out_post > options.outlier_posterior_threshold:
        return True
    return detection_mahalanobis(det, T_cam_obj, symmetries) > options.mahalanobis_threshold


def reassociate(
    problem: SceneProblem, estimate: SceneEstimate, options: PipelineOptions
) -> tuple[SceneProblem, int, int]:
    """Re-check the associations at the solution; returns (problem, detached, attached).

    Objects with a flagged detection (outlier posterior > threshold, or Mahalanobis beyond the gate)
    are regrouped in the world frame at the solved cameras: the group with the most score stays
    the object, restarted at its consensus component (the solve may have settled on one detection
    while the others agree elsewhere), the other groups become objects of their own (detached).
    Then single-detection objects that agree with an object of their label, in a view that object
    does not use, join it (attached). The returned problem is ``problem`` itself if nothing changed.
    """
    cams = {c.view_id: c.T_world_cam for c in estimate.cameras}
    dets = {d.index: d for d in problem.detections}  # supports name detections by index (an id)
    objects: list[ObjectHypothesis] = []
    detached = 0
    changed = False
    for obj in estimate.objects:
        members = [dets[s.detection_index] for s in obj.support if dets[s.detection_index].view_id in cams]
        if not members:
            continue
        flagged = [
            _flagged(
                dets[s.detection_index],
                s.component_posteriors,
                invert_pose(cams[dets[s.detection_index].view_id]) @ obj.T_world_obj,
                problem.symmetries[obj.obj_id],
                options,
            )
            for s in obj.support
            if dets[s.detection_index].view_id in cams
        ]
        if len(members) < 2 or not any(flagged):
            objects.append(
                ObjectHypothesis(obj.obj_id, tuple(sorted(d.index for d in members)), obj.T_world_obj)
            )
            continue
        groups = associate_known_cameras(
            members, cams, problem.symmetries, problem.corners, options.association
        )
        groups = sorted(groups, key=lambda h: -sum(dets[i].score for i in h.detections))
        main = groups[0]
        d_main, _ = symmetric_distance(
            main.T_world_obj_init,
            obj.T_world_obj,
            problem.corners[obj.obj_id],
            problem.symmetries[obj.obj_id],
        )
        if len(groups) == 1 and float(d_main) < options.association.threshold:
            # Same members, and the consensus is where the solve went: the flag is a real outlier
            # that no regrouping explains; detach the flagged ones.
            keep = [d.index for d, f in zip(members, flagged, strict=True) if not f]
            gone = [d for d, f in zip(members, flagged, strict=True) if f]
            if not keep:
                objects.append(
                    ObjectHypothesis(obj.obj_id, tuple(sorted(d.index for d in members)), obj.T_world_obj)
                )
                continue
            objects.append(ObjectHypothesis(obj.obj_id, tuple(sorted(keep)), obj.T_world_obj))
            for d in gone:
                objects.append(
                    ObjectHypothesis(d.obj_id, (d.index,), cams[d.view_id] @ d.components[0].T_cam_obj)
                )
            detached += len(gone)
            changed = True
            continue
        objects.extend(groups)
        detached += sum(len(g.detections) for g in groups[1:])
        changed = True
    attached = 0
    # Attach single-detection objects to a multi-detection object of their label that they agree with.
    multi = [k for k, o in enumerate(objects) if len(o.detections) > 1]
    merged: set[int] = set()
    for k, o in enumerate(objects):
        if len(o.detections) != 1:
            continue
        det = dets[o.detections[0]]
        world = np.einsum("ij,cjk->cik", cams[det.view_id], component_poses(det))
        best, best_d = None, options.association.threshold
        for m in multi:
            target = objects[m]
            if target.obj_id != det.obj_id or any(dets[i].view_id == det.view_id for i in target.detections):
                continue
            dd, _ = symmetric_distance(
                world,
                target.T_world_obj_init[None],
                problem.corners[det.obj_id],
                problem.symmetries[det.obj_id],
            )
            if float(dd.min()) < best_d:
                best, best_d = m, float(dd.min())
        if best is not None:
            target = objects[best]
            objects[best] = ObjectHypothesis(
                target.obj_id, tuple(sorted((*target.detections, det.index))), target.T_world_obj_init
            )
            merged.add(k)
            attached += 1
    if not changed and not attached:
        return problem, 0, 0
    objects = sorted((o for k, o in enumerate(objects) if k not in merged), key=lambda o: o.detections[0])
    new = dataclasses.replace(problem, objects=tuple(objects), T_world_cam_init=dict(cams))
    return new, detached, attached
