"""From a dataset and pose distributions to one :class:`~sceneopt.problem.SceneProblem` per scene.

``build_problems`` checks the input against the dataset (``sceneopt.frontend.validation``), turns
every distribution into a :class:`~sceneopt.problem.SceneDetection` (``sceneopt.frontend.components``),
associates detections to objects and initialises cameras (known cameras:
``sceneopt.frontend.association``; unknown: ``sceneopt.frontend.ransac`` +
``sceneopt.frontend.initialization``) and reports, per scene, the views skipped for having no
detection and the view groups with their own gauge. The symmetry sets and box corners are built
once per call, for all scenes.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eprogdr.bop.records import ObjectModel
from eprogdr.bop.symmetry import symmetry_transforms
from eprogdr.distribution import DetectionDistribution
from eprogdr.errors import InputError
from eprogdr.geometry import bbox_corners
from sceneopt.frontend.association import associate_known_cameras
from sceneopt.frontend.components import make_detection
from sceneopt.frontend.initialization import initialize_unknown_cameras
from sceneopt.frontend.options import CAMERA_MODES, PipelineOptions
from sceneopt.frontend.ransac import match_views
from sceneopt.frontend.support import UnfusedObject
from sceneopt.frontend.validation import DatasetLike, validate_detections
from sceneopt.problem import SceneProblem, View


@dataclass(frozen=True)
class SceneReport:
    """What the front-end did with one scene (view ids are BOP im_ids).

    skipped_views: views without any detection (left out). view_groups: groups of views solved
    together; free_gauge[g]: group g has no camera prior, so its frame is fixed by a gauge prior on
    ``gauge_views[g]`` (unknown cameras). detached / attached: detections re-associated after the
    solve. build_seconds: wall time of building this scene's problem. fused / unfused: the objects
    the support policy fused (a count) and did not fuse (their views keep their own estimates);
    dissents: detections of fused objects whose view keeps its own estimate. unplaced: views
    (unknown cameras) that the solve did not place with consistent support; each is its own view
    group in ``view_groups`` and keeps its single-view estimates.
    """

    scene_id: int
    n_views: int
    n_detections: int
    n_objects: int
    skipped_views: tuple[int, ...]
    view_groups: tuple[tuple[int, ...], ...]
    free_gauge: tuple[bool, ...]
    gauge_views: tuple[int, ...]
    detached: int = 0
    attached: int = 0
    build_seconds: float = 0.0
    fused: int = 0
    unfused: tuple[UnfusedObject, ...] = ()
    dissents: int = 0
    unplaced: tuple[int, ...] = ()

    @property
    def messages(self) -> list[str]:
        out = []
        if self.skipped_views:
            out.append(f"scene {self.scene_id}: views {list(self.skipped_views)} have no detections; skipped")
        if self.unplaced:
            out.append(
                f"scene {self.scene_id}: views {list(self.unplaced)} could not be placed consistently "
                "with the others; each keeps its single-view estimates"
            )
        if len(self.view_groups) > 1:
            parts = [
                f"{list(g)} (gauge at view {gv})" if free else f"{list(g)} (anchored by camera priors)"
                for g, free, gv in zip(self.view_groups, self.free_gauge, self.gauge_views, strict=True)
            ]
            out.append(
                f"scene {self.scene_id}: {len(self.view_groups)} disconnected view groups, each in its "
                f"own frame: " + ", ".join(parts)
            )
        return out


@dataclass(frozen=True, eq=False)
class CameraPrior:
    """A user's prior on one camera: T_world_cam (4, 4) and the (6, 6) covariance of ξ."""

    T_world_cam: np.ndarray
    covariance: np.ndarray


def object_geometry(
    models: Mapping[int, ObjectModel], n_continuous: int = 64
) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """(symmetries, corners) per obj_id: (S, 4, 4) identity first, and the (8, 3) box corners."""
    syms = {i: symmetry_transforms(m, n_continuous=n_continuous) for i, m in models.items()}
    corners = {i: bbox_corners(m.bbox_min, m.bbox_size) for i, m in models.items()}
    return syms, corners


def _prior_covariance(options: PipelineOptions) -> np.ndarray | None:
    if options.camera_prior_sigma_rot is None:
        return None
    return np.diag([options.camera_prior_sigma_rot**2] * 3 + [options.camera_prior_sigma_trans**2] * 3)


def build_problems(
    dataset: DatasetLike,
    split: str,
    detections: Sequence[DetectionDistribution],
    cameras: str = "known",
    options: PipelineOptions | None = None,
    *,
    source: Path | None = None,
    camera_priors: Mapping[tuple[int, int], CameraPrior] | None = None,
    scene_ids: Sequence[int] | None = None,
    progress: Callable[[SceneReport], None] | None = None,
) -> tuple[list[SceneProblem], list[SceneReport]]:
    """One :class:`SceneProblem` and one :class:`SceneReport` per scene with detections.

    cameras: "known" (dataset camera poses, fixed or priors, see ``PipelineOptions``) or "unknown"
    (RANSAC + spanning tree). camera_priors: (scene_id, im_id) -> prior, used with unknown cameras
    (partially known cameras: those views anchor their group and relax RANSAC's inlier minimum).
    source: the distribution file, named in errors. scene_ids: restrict to these scenes.
    progress: called with each scene's report once its problem is built.
    """
    options = options or PipelineOptions()
    if cameras not in CAMERA_MODES:
        raise InputError(f"expected one of {list(CAMERA_MODES)}, got {cameras!r}", field="cameras")
    models = dataset.models()
    validate_detections(dataset, split, detections, models, source)
    symmetries, corners = object_geometry(models, options.n_continuous)
    by_scene: dict[int, list[DetectionDistribution]] = {}
    for det in detections:
        if det.distribution.score >= options.score_threshold:
            by_scene.setdefault(det.scene_id, []).append(det)
    wanted = sorted(by_scene) if scene_ids is None else [s for s in scene_ids if s in by_scene]
    problems, reports = [], []
    for sid in wanted:
        t0 = time.perf_counter()
        problem, report = _build_scene(
            dataset, split, sid, by_scene[sid], cameras, options, symmetries, corners, camera_priors or {}
        )
        report = dataclasses.replace(report, build_seconds=time.perf_counter() - t0)
        problems.append(problem)
        reports.append(report)
        if progress is not None:
            progress(report)
    return problems, reports


def _camera_file(dataset: DatasetLike, split: str, scene_id: int) -> Path | None:
    """The scene_camera.json of a scene, for error messages (None for datasets not on disk)."""
    root = getattr(dataset, "root", None)
    return None if root is None else Path(root) / split / f"{scene_id:06d}" / "scene_camera.json"


def _build_scene(
    dataset: DatasetLike,
    split: str,
    scene_id: int,
    dets: Sequence[DetectionDistribution],
    cameras: str,
    options: PipelineOptions,
    symmetries: Mapping[int, np.ndarray],
    corners: Mapping[int, np.ndarray],
    camera_priors: Mapping[tuple[int, int], CameraPrior],
) -> tuple[SceneProblem, SceneReport]:
    scene = dataset.scene(split, scene_id)
    seen = sorted({d.im_id for d in dets})
    skipped = tuple(sorted(set(scene.images) - set(seen)))
    prior_cov = _prior_covariance(options)
    views = []
    for im_id in seen:
        rec = scene.images[im_id]
        w, h = dataset.image_size(rec)
        T_prior, cov = None, None
        if cameras == "known":
            if rec.camera.T_world_cam is None:
                raise InputError(
                    f"--cameras known needs camera poses, but scene {scene_id} image {im_id} has no "
                    "cam_R_w2c/cam_t_w2c",
                    path=_camera_file(dataset, split, scene_id),
                    field="cam_R_w2c",
                )
            T_prior, cov = rec.camera.T_world_cam, prior_cov
        elif (scene_id, im_id) in camera_priors:
            p = camera_priors[(scene_id, im_id)]
            T_prior, cov = (
                np.asarray(p.T_world_cam, dtype=np.float64),
                np.asarray(p.covariance, dtype=np.float64),
            )
        views.append(
            View(
                view_id=im_id,
                K=rec.camera.K,
                width=int(w),
                height=int(h),
                T_world_cam_prior=T_prior,
                prior_covariance=cov,
                image_path=rec.rgb_path,
            )
        )
    det_objs = tuple(
        make_detection(
            i,
            d.im_id,
            d.distribution,
            symmetries[d.distribution.obj_id],
            corners[d.distribution.obj_id],
            options.component,
        )
        for i, d in enumerate(sorted(dets, key=lambda d: d.im_id))
    )
    view_ids = [v.view_id for v in views]
    front = det_objs
    if options.front_end == "top":
        front = tuple(dataclasses.replace(d, components=d.components[:1]) for d in det_objs)
    if cameras == "known":
        T_init = {v.view_id: v.T_world_cam_prior for v in views}
        objects = associate_known_cameras(front, T_init, symmetries, corners, options.association)
        groups, free, gauge = (tuple(view_ids),), (False,), (view_ids[0],)
    else:
        priors = {v.view_id: v.T_world_cam_prior for v in views if v.T_world_cam_prior is not None}
        links = match_views(front, view_ids, symmetries, corners, options.ransac, priors)
        init = initialize_unknown_cameras(
            front, view_ids, links, symmetries, corners, options.association, priors
        )
        T_init, objects, groups = init.T_world_cam, init.objects, init.view_groups
        free, gauge = init.free_gauge, init.roots
        # The gauge view of a free group goes first so that the solver anchors it.
        groups = tuple((r, *[v for v in g if v != r]) for g, r in zip(groups, gauge, strict=True))
    used = {s for s in symmetries if any(d.obj_id == s for d in det_objs)}
    problem = SceneProblem(
        scene_id=scene_id,
        views=tuple(views),
        detections=det_objs,
        objects=objects,
        T_world_cam_init=T_init,
        view_groups=tuple(groups),
        symmetries={s: symmetries[s] for s in used},
        corners={s: corners[s] for s in used},
        cameras_known=cameras == "known",
    )
    report = SceneReport(
        scene_id, len(views), len(det_objs), len(objects), skipped, tuple(groups), tuple(free), tuple(gauge)
    )
    return problem, report
