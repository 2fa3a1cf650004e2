"""Incremental scene estimation with iSAM2: add one view at a time, get the updated scene.

Each view's detections become the same factors as in the batch solver (max-sum / max
``gtsam.CustomFactor`` or the robust-Gaussian baseline) and go to ``gtsam.ISAM2`` with the new
variables. New cameras are initialised from ``T_world_cam_init``, else from an already
estimated object they see (T_world_cam = T_world_obj · Z_top⁻¹); new objects from their first
detection (T_world_obj = T_world_cam · Z_top). The gauge is the first view added while no camera
is anchored by a prior (the batch solver picks the first view of the group, so the two agree
when views are added in view-group order). After each view a few extra iSAM2 updates relinearise
until the estimate settles, so after all views the result matches ``solve_scene``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from eprogdr.errors import InputError
from eprogdr.geometry import check_pose, invert_pose
from sceneopt.graph.estimate_report import (
    DetectionPosteriors,
    DetectionRow,
    SceneStructure,
    SolvedPoses,
    SolveTrace,
    build_estimate,
    marginal_covariances,
    nonfinite_notes,
    snapshot,
)
from sceneopt.graph.factors.custom_mixture import mixture_custom_factor
from sceneopt.graph.factors.mixture_model import (
    DetectionMixture,
    detection_mixtures,
    sqrt_information,
)
from sceneopt.graph.factors.robust_gaussian import robust_gaussian_factor, top_component
from sceneopt.graph.layout import aligned_mixture, camera_key, object_key
from sceneopt.graph.mixture_terms import build_terms, evaluate_terms
from sceneopt.methods import INCREMENTAL_METHODS, Method, check_method
from sceneopt.problem import ObjectHypothesis, SceneDetection, SceneProblem, View
from sceneopt.scene import SceneEstimate, SolverStep


@dataclass(frozen=True)
class IncrementalOptions:
    """relinearize_threshold: iSAM2 relinearises a variable whose update exceeds this (rad / m);
    1e-6 keeps the linearisation point within the accuracy the batch comparison asks for.
    extra_updates: further iSAM2 updates after each view (stops early once the largest pose
    change is below ``settle_tolerance``)."""

    relinearize_threshold: float = 1e-6
    extra_updates: int = 10
    settle_tolerance: float = 1e-9
    cauchy_k: float = 2.0
    compute_covariances: bool = True


def _pose_change(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)))


class IncrementalScene:
    """Views arrive one by one: ``add_view(view, detections, object_ids)`` -> :class:`SceneEstimate`.

    ``object_ids[i]`` names the physical object (any int, e.g. an index of the association's
    object list) that ``detections[i]`` supports; unseen ids create new objects.
    symmetries / corners: per label, as in :class:`SceneProblem`.
    """

    def __init__(
        self,
        scene_id: int = 0,
        method: Method = "max-sum",
        symmetries: Mapping[int, np.ndarray] | None = None,
        corners: Mapping[int, np.ndarray] | None = None,
        options: IncrementalOptions | None = None,
    ):
        if method == "hybrid":
            raise InputError(
                "incremental solving does not take 'hybrid' (the exact hybrid solver needs all views "
                "at once: use solve_scene)",
                field="method",
            )
        self.scene_id = int(scene_id)
        self.method = check_method(method, INCREMENTAL_METHODS)
        self.symmetries = dict(symmetries or {})
        self.corners = dict(corners or {})
        self.options = options or IncrementalOptions()
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.options.relinearize_threshold)
        params.relinearizeSkip = 1
        self._isam = gtsam.ISAM2(params)
        self._views: dict[int, View] = {}
        self._cam_fixed: dict[int, np.ndarray] = {}  # fixed and gauge cameras
        self._cam_vars: set[int] = set()
        self._anchored = False
        self._objects: dict[int, int] = {}  # object id -> label
        self._object_init: dict[int, np.ndarray] = {}
        self._rows: list[tuple[SceneDetection, DetectionMixture, int]] = []
        self._estimate = gtsam.Values()
        self._history: list[SolverStep] = []
        self._cam_init: dict[int, np.ndarray] = {}

    # -- state ---------------------------------------------------------------------------------
    def _cam_pose(self, v: int) -> np.ndarray:
        return self._cam_fixed[v] if v in self._cam_fixed else self._estimate.atPose3(camera_key(v)).matrix()

    def _obj_pose(self, o: int) -> np.ndarray:
        return self._estimate.atPose3(object_key(o)).matrix()

    @property
    def problem(self) -> SceneProblem:
        """Everything added so far as a batch problem (initial values as the incremental solver used)."""
        dets = tuple(d for d, _, _ in self._rows)
        objs = tuple(
            ObjectHypothesis(
                obj_id=self._objects[o],
                detections=tuple(d.index for d, _, oo in self._rows if oo == o),
                T_world_obj_init=self._object_init[o],
            )
            for o in sorted(self._objects)
        )
        return SceneProblem(
            scene_id=self.scene_id,
            views=tuple(self._views[v] for v in self._views),
            detections=dets,
            objects=objs,
            T_world_cam_init=dict(self._cam_init),
            view_groups=(tuple(self._views),),
            symmetries=self.symmetries,
            corners=self.corners,
            cameras_known=False,
        )

    # -- update --------------------------------------------------------------------------------
    def add_view(
        self,
        view: View,
        detections: Sequence[SceneDetection],
        object_ids: Sequence[int],
        T_world_cam_init: np.ndarray | None = None,
    ) -> SceneEstimate:
        """Add one view and its detections; returns the scene estimated from all views so far."""
        v = int(view.view_id)
        if v in self._views:
            raise InputError(f"view {v} was already added", field="view.view_id")
        if len(object_ids) != len(detections):
            raise InputError(
                f"expected one object id per detection ({len(detections)}), got {len(object_ids)}",
                field="object_ids",
            )
        for d in detections:
            if d.view_id != v:
                raise InputError(
                    f"detection {d.index} belongs to view {d.view_id}, not {v}", field="detections"
                )
        known = {d.index for d, _, _ in self._rows}
        for d in detections:
            if d.index in known:
                raise InputError(f"detection index {d.index} was already added", field="detections")
        mixtures = detection_mixtures(list(detections))
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()

        # Camera: fixed prior, prior with covariance, or free (gauge if nothing is anchored yet).
        T_init = None if T_world_cam_init is None else check_pose(T_world_cam_init, field="T_world_cam_init")
        fixed_pose = None
        if view.T_world_cam_prior is not None:
            T_prior = check_pose(view.T_world_cam_prior, field=f"views[{v}].T_world_cam_prior")
            if view.prior_covariance is None:
                fixed_pose = T_prior
            else:
                R, _ = sqrt_information(view.prior_covariance, f"views[{v}].prior_covariance")
                graph.push_back(
                    gtsam.PriorFactorPose3(
                        camera_key(v), gtsam.Pose3(T_prior), gtsam.noiseModel.Gaussian.Information(R.T @ R)
                    )
                )
                T_init = T_prior if T_init is None else T_init
            self._anchored = True
        elif T_init is None:
            for mix, o in zip(mixtures, object_ids, strict=True):
                if o in self._objects:
                    T_init = self._obj_pose(o) @ invert_pose(mix.Z[top_component(mix)])
                    break
        if fixed_pose is None and T_init is None:
            if self._anchored or self._views:
                raise InputError(
                    f"view {v} sees no estimated object and has no camera prior or initial pose",
                    field="T_world_cam_init",
                )
            T_init = np.eye(4)
        if fixed_pose is None and not self._anchored and view.T_world_cam_prior is None:
            fixed_pose = T_init  # the gauge
            self._anchored = True
        self._views[v] = view
        if fixed_pose is not None:
            self._cam_fixed[v] = fixed_pose
            self._cam_init[v] = fixed_pose
        else:
            self._cam_vars.add(v)
            self._cam_init[v] = T_init
            values.insert(camera_key(v), gtsam.Pose3(T_init))
        T_wc_now = fixed_pose if fixed_pose is not None else T_init

        for d, mix, o in zip(detections, mixtures, object_ids, strict=True):
            o = int(o)
            if o not in self._objects:
                self._objects[o] = d.obj_id
                T_wo = T_wc_now @ mix.Z[top_component(mix)]
                self._object_init[o] = T_wo
                values.insert(object_key(o), gtsam.Pose3(T_wo))
            elif self._objects[o] != d.obj_id:
                raise InputError(
                    f"detection {d.index} has label {d.obj_id}, object {o} has {self._objects[o]}",
                    field="object_ids",
                )
            T_wo_now = (
                values.atPose3(object_key(o)).matrix() if values.exists(object_key(o)) else self._obj_pose(o)
            )
            ckey = None if fixed_pose is not None else camera_key(v)
            sym, pts = self.symmetries.get(d.obj_id), self.corners.get(d.obj_id)
            if self.method == "robust-gaussian":
                mix_a = aligned_mixture(mix, T_wc_now, T_wo_now, sym, pts)
                graph.push_back(
                    robust_gaussian_factor(mix_a, object_key(o), ckey, fixed_pose, self.options.cauchy_k)
                )
            else:
                graph.push_back(
                    mixture_custom_factor(self.method, mix, object_key(o), ckey, fixed_pose, sym, pts)
                )
            self._rows.append((d, mix, o))

        self._isam.update(graph, values)
        self._estimate = self._isam.calculateEstimate()
        for _ in range(self.options.extra_updates):
            before = self._estimate
            self._isam.update()
            self._estimate = self._isam.calculateEstimate()
            change = max(
                (
                    _pose_change(before.atPose3(k).matrix(), self._estimate.atPose3(k).matrix())
                    for k in self._estimate.keys()
                ),
                default=0.0,
            )
            if change < self.options.settle_tolerance:
                break
        return self.estimate()

    def estimate(self) -> SceneEstimate:
        """The current scene (posteriors at the current estimate, iSAM2 marginal covariances)."""
        objs = {o: self._obj_pose(o) for o in self._objects}
        cams = {v: self._cam_pose(v) for v in self._views if v in self._cam_fixed or v in self._cam_vars}
        var_cams = sorted(self._cam_vars)
        slot = {c: i for i, c in enumerate(var_cams)}
        oslot = {o: i for i, o in enumerate(sorted(objs))}
        terms = build_terms(
            [m for _, m, _ in self._rows],
            [d.view_id for d, _, _ in self._rows],
            [d.obj_id for d, _, _ in self._rows],
            [slot.get(d.view_id, -1) for d, _, _ in self._rows],
            [oslot[o] for _, _, o in self._rows],
            [self._cam_fixed.get(d.view_id) for d, _, _ in self._rows],
            self.symmetries,
            self.corners,
        )
        cam_arr = np.stack([cams[c] for c in var_cams]) if var_cams else np.zeros((0, 4, 4))
        obj_arr = np.stack([objs[o] for o in sorted(objs)])
        post = evaluate_terms(terms, cam_arr, obj_arr, "max-sum", False)
        error = float(self._isam.getFactorsUnsafe().error(self._estimate))
        self._history.append(snapshot(len(self._history), error, objs, cams))
        notes: list[str] = []
        covs: dict[int, np.ndarray | None] = {}
        keys = [camera_key(c) for c in var_cams] + [object_key(o) for o in sorted(objs)]
        if self.options.compute_covariances:

            class _IsamMarginals:
                def __init__(self, isam: gtsam.ISAM2):
                    self.isam = isam

                def marginalCovariance(self, key: int) -> np.ndarray:  # noqa: N802 (gtsam's name)
                    return self.isam.marginalCovariance(key)

            covs, notes = marginal_covariances(lambda: _IsamMarginals(self._isam), keys)
        notes += nonfinite_notes(post, [d.index for d, _, _ in self._rows])
        selected = [top_component(m) for _, m, _ in self._rows] if self.method == "robust-gaussian" else None
        rows = [
            DetectionRow(d.index, d.view_id, o, d.score, m.num_components, d.outlier_weight > 0)
            for d, m, o in self._rows
        ]
        return build_estimate(
            SceneStructure(
                scene_id=self.scene_id,
                method=self.method,
                object_ids=dict(self._objects),
                group_of_view=dict.fromkeys(self._views, 0),
                view_groups=(tuple(self._views),),
            ),
            SolvedPoses(
                objs=objs,
                cams=cams,
                fixed_cams=frozenset(self._cam_fixed),
                obj_covs={o: covs.get(object_key(o)) for o in objs},
                cam_covs={c: covs.get(camera_key(c)) for c in var_cams},
            ),
            DetectionPosteriors(rows, post, selected),
            SolveTrace(self._history, error, notes),
        )
