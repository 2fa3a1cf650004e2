"""Which poses of a :class:`SceneProblem` are variables, and how each detection links them.

A camera is *fixed* (a constant folded into its detections' factors) when it has a prior without
covariance, when the problem says cameras are known, or when it is the gauge of a view group with
no other anchor; it is a *prior* variable when its prior has a covariance, and *free* otherwise.
Every error names the offending field.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import gtsam
import numpy as np

from eprogdr.errors import InputError
from eprogdr.geometry import check_pose
from sceneopt.graph.factors.mixture_model import (
    DetectionMixture,
    detection_mixtures,
    sqrt_information,
)
from sceneopt.graph.factors.symmetry_alignment import align_to_symmetry
from sceneopt.problem import SceneDetection, SceneProblem, View


def camera_key(view_id: int) -> int:
    return gtsam.symbol("c", int(view_id))


def object_key(object_index: int) -> int:
    return gtsam.symbol("o", int(object_index))


@dataclass(frozen=True, eq=False)
class FactorRow:
    """One detection factor: ``object_index`` is the position in ``problem.objects``."""

    detection: SceneDetection
    mixture: DetectionMixture
    object_index: int


@dataclass(frozen=True, eq=False)
class GraphLayout:
    """cam_init: view_id -> (4, 4); cam_state: view_id -> "fixed" | "gauge" | "prior" | "free";
    prior_sqrt_info, prior_pose: view_id -> (6, 6), (4, 4) for "prior" cameras;
    group_of_view: view_id -> group."""

    problem: SceneProblem
    rows: tuple[FactorRow, ...]
    cam_init: dict[int, np.ndarray]
    cam_state: dict[int, str]
    prior_sqrt_info: dict[int, np.ndarray]
    prior_pose: dict[int, np.ndarray]
    group_of_view: dict[int, int]
    view_groups: tuple[tuple[int, ...], ...]
    skipped_views: tuple[int, ...]

    @property
    def variable_cameras(self) -> tuple[int, ...]:
        return tuple(v for v, s in sorted(self.cam_state.items()) if s in ("prior", "free"))

    def camera_is_fixed(self, view_id: int) -> bool:
        return self.cam_state[view_id] in ("fixed", "gauge")

    @property
    def object_indices(self) -> tuple[int, ...]:
        return tuple(range(len(self.problem.objects)))


def _view_prior(view: View) -> tuple[np.ndarray | None, np.ndarray | None]:
    where = f"views[{view.view_id}]"
    if view.T_world_cam_prior is None:
        if view.prior_covariance is not None:
            raise InputError("a prior covariance needs T_world_cam_prior", field=f"{where}.prior_covariance")
        return None, None
    T = check_pose(view.T_world_cam_prior, field=f"{where}.T_world_cam_prior")
    if view.prior_covariance is None:
        return T, None
    R, _ = sqrt_information(view.prior_covariance, f"{where}.prior_covariance")
    return T, R


def build_layout(problem: SceneProblem) -> GraphLayout:
    """Validate the problem and decide variables, priors and gauges."""
    views = {}
    for v in problem.views:
        if v.view_id in views:
            raise InputError(f"duplicate view id {v.view_id}", field="views")
        views[v.view_id] = v
    dets = {}
    for d in problem.detections:
        if d.index in dets:
            raise InputError(f"duplicate detection index {d.index}", field="detections")
        if d.view_id not in views:
            raise InputError(f"refers to unknown view {d.view_id}", field=f"detections[{d.index}].view_id")
        dets[d.index] = d
    pairs: list[tuple[SceneDetection, int]] = []
    owner: dict[int, int] = {}
    for o, obj in enumerate(problem.objects):
        where = f"objects[{o}]"
        if len(obj.detections) == 0:
            raise InputError("an object needs at least one supporting detection", field=f"{where}.detections")
        check_pose(obj.T_world_obj_init, field=f"{where}.T_world_obj_init")
        for i in obj.detections:
            if i not in dets:
                raise InputError(f"refers to unknown detection {i}", field=f"{where}.detections")
            if i in owner:
                raise InputError(
                    f"detection {i} already belongs to objects[{owner[i]}]", field=f"{where}.detections"
                )
            if dets[i].obj_id != obj.obj_id:
                raise InputError(
                    f"detection {i} has label {dets[i].obj_id}, the object {obj.obj_id}",
                    field=f"{where}.detections",
                )
            owner[i] = o
            pairs.append((dets[i], o))
    mixtures = detection_mixtures([d for d, _ in pairs])
    rows = [FactorRow(d, m, o) for (d, o), m in zip(pairs, mixtures, strict=True)]
    used = sorted({r.detection.view_id for r in rows})
    skipped = tuple(sorted(set(views) - set(used)))

    cam_init: dict[int, np.ndarray] = {}
    cam_state: dict[int, str] = {}
    prior_R: dict[int, np.ndarray] = {}
    prior_T: dict[int, np.ndarray] = {}
    for vid in sorted(views):
        T_prior, R = _view_prior(views[vid])
        init = problem.T_world_cam_init.get(vid)
        if init is not None:
            init = check_pose(init, field=f"T_world_cam_init[{vid}]")
        if T_prior is not None and R is None:
            cam_init[vid], cam_state[vid] = T_prior, "fixed"
        elif T_prior is not None:
            cam_init[vid], cam_state[vid] = (init if init is not None else T_prior), "prior"
            prior_R[vid], prior_T[vid] = R, T_prior
        elif vid in used or problem.cameras_known:
            if init is None:
                raise InputError(
                    f"view {vid} has neither a camera prior nor an initial pose", field="T_world_cam_init"
                )
            cam_init[vid] = init
            cam_state[vid] = "fixed" if problem.cameras_known else "free"

    groups = [tuple(int(v) for v in g if int(v) in views) for g in problem.view_groups]
    grouped = {v for g in groups for v in g}
    groups += [(v,) for v in sorted(views) if v not in grouped]
    group_of_view = {}
    for gi, g in enumerate(groups):
        for v in g:
            if v in group_of_view:
                raise InputError(f"view {v} is in more than one view group", field="view_groups")
            group_of_view[v] = gi
        members = [v for v in g if v in cam_state and v in used]
        anchored = any(cam_state[v] in ("fixed", "prior") for v in g if v in cam_state)
        if members and not anchored:
            cam_state[members[0]] = "gauge"
    return GraphLayout(
        problem, tuple(rows), cam_init, cam_state, prior_R, prior_T, group_of_view, tuple(groups), skipped
    )


def aligned_mixture(
    mixture: DetectionMixture,
    T_world_cam: np.ndarray,
    T_world_obj: np.ndarray,
    symmetries: np.ndarray | None,
    corners: np.ndarray | None,
) -> DetectionMixture:
    """The mixture with every component replaced by its symmetry copy nearest T_world_obj."""
    if symmetries is None or corners is None or np.asarray(symmetries).shape[0] <= 1:
        return mixture
    Z, R = align_to_symmetry(
        T_world_cam[None],
        T_world_obj[None],
        mixture.Z[None],
        mixture.sqrt_info[None],
        np.asarray(symmetries, dtype=np.float64),
        np.asarray(corners, dtype=np.float64),
    )
    cov = np.linalg.inv(np.swapaxes(R[0], -1, -2) @ R[0])
    return replace(mixture, Z=Z[0], sqrt_info=R[0], covariance=cov)
