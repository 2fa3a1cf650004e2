"""The main job: pose distributions in, solved scenes out.

1. the distributions come from a file or from any :class:`~eprogdr.sources.DistributionSource`
   (``distributions_from_source``: the simulator, or the network's estimator given the boxes; the
   pipeline does not know which);
2. ``build_problems`` (``sceneopt.frontend.problems``) validates them and builds every scene's
   problem once;
3. ``optimize_scenes`` solves each problem (``sceneopt.graph.solver``), re-associates
   (``sceneopt.frontend.reassociation``) and solves again when associations changed, then tests
   every detection against its fused object (``sceneopt.frontend.agreement``): a view keeps the
   fused pose only where its own distribution finds it plausible. Before that, with unknown
   cameras, a view whose camera the solve did not place with consistent support leaves its group
   (``sceneopt.frontend.placement``) and keeps its single-view estimates.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from eprogdr.bop.detections import Detection
from eprogdr.distribution import DetectionDistribution
from eprogdr.sources import DistributionSource
from sceneopt.frontend.agreement import apply_support_policy
from sceneopt.frontend.options import CAMERA_MODES, PipelineOptions
from sceneopt.frontend.placement import detach_views, unplaced_views
from sceneopt.frontend.problems import CameraPrior, SceneReport, build_problems, object_geometry
from sceneopt.frontend.reassociation import detection_mahalanobis, reassociate
from sceneopt.frontend.support import SupportPolicy
from sceneopt.frontend.validation import DatasetLike, validate_detections
from sceneopt.methods import Method, check_method
from sceneopt.problem import SceneProblem
from sceneopt.scene import SceneEstimate

__all__ = [
    "CAMERA_MODES",
    "CameraPrior",
    "PipelineOptions",
    "SceneReport",
    "SolvedScene",
    "SupportPolicy",
    "build_problems",
    "detection_mahalanobis",
    "distributions_from_source",
    "object_geometry",
    "optimize_scenes",
    "reassociate",
    "validate_detections",
]


def distributions_from_source(
    dataset: DatasetLike,
    split: str,
    source: DistributionSource,
    scene_ids: Sequence[int] | None = None,
    detections: Sequence[Detection] | None = None,
) -> list[DetectionDistribution]:
    """Every image's distributions from ``source``, scenes and images in id order.

    detections: the 2D boxes to explain (each image gets its own, an image without any gets []);
    None lets the source pick its own (the simulator's ground-truth ones; the estimator needs boxes
    and says so). The source is used only through the ``DistributionSource`` protocol, so the
    simulator and ``eprogdr.estimator.Estimator`` are interchangeable here.
    """
    if not isinstance(source, DistributionSource):
        raise TypeError(f"{type(source).__name__} has no distributions_for_image(record, detections)")
    by_image: dict[tuple[int, int], list[Detection]] = {}
    for d in detections or ():
        by_image.setdefault((d.scene_id, d.im_id), []).append(d)
    out: list[DetectionDistribution] = []
    for sid in dataset.scene_ids(split) if scene_ids is None else scene_ids:
        scene = dataset.scene(split, sid)
        for im_id in sorted(scene.images):
            boxes = None if detections is None else by_image.get((sid, im_id), [])
            out.extend(source.distributions_for_image(scene.images[im_id], boxes))
    return out


@dataclass(frozen=True, eq=False)
class SolvedScene:
    """A solved scene: the (possibly re-associated) problem, its estimate and the wall time (s) of
    building and solving it."""

    problem: SceneProblem
    estimate: SceneEstimate
    report: SceneReport
    seconds: float


def _groups_fields(problem: SceneProblem) -> dict[str, tuple]:
    """The report's view-group fields of a problem whose groups changed after the front-end."""
    prior = {v.view_id for v in problem.views if v.T_world_cam_prior is not None}
    return {
        "view_groups": problem.view_groups,
        "free_gauge": tuple(not any(v in prior for v in g) for g in problem.view_groups),
        "gauge_views": tuple(g[0] for g in problem.view_groups),
    }


def optimize_scenes(
    problems: Sequence[SceneProblem],
    reports: Sequence[SceneReport],
    method: Method = "max-sum",
    solver_options: Any = None,
    options: PipelineOptions | None = None,
    progress: Callable[[SolvedScene], None] | None = None,
) -> list[SolvedScene]:
    """Solve every problem, re-associate, solve again when associations changed, then apply the
    support policy ``options.support``: each detection is tested against its fused object; objects
    that too few views support are not fused (their views keep their own estimates; listed in the
    report and the notes), dissenting views of fused objects keep their own estimates.

    ``progress`` is called after each scene. The estimates list skipped views from the reports.
    """
    # Imported here: the solver pulls in gtsam, which the front-end and the simulator do not need.
    from sceneopt.graph.solver import solve_scene

    method = check_method(method)  # before any scene is solved
    options = options or PipelineOptions()
    out = []
    for problem, report in zip(problems, reports, strict=True):
        t0 = time.perf_counter()
        estimate = solve_scene(problem, method=method, options=solver_options)
        detached = attached = 0
        if options.reassociate:
            for _ in range(options.reassociation_rounds):
                new, d, a = reassociate(problem, estimate, options)
                if new is problem:
                    break
                problem, detached, attached = new, detached + d, attached + a
                estimate = solve_scene(problem, method=method, options=solver_options)
        # The floor for unknown cameras: a view the solve did not place with consistent support
        # leaves its group and keeps its single-view rows. Each round detaches at least one view.
        unplaced: tuple[int, ...] = ()
        for _ in range(len(problem.views)):
            views = unplaced_views(problem, estimate, options.ransac)
            if not views:
                break
            unplaced += views
            problem = detach_views(problem, estimate, views)
            estimate = solve_scene(problem, method=method, options=solver_options)
        if unplaced:
            estimate = dataclasses.replace(
                estimate,
                notes=estimate.notes
                + tuple(
                    f"view {v}: fewer than {options.ransac.min_inliers} of its detections agree with the "
                    "objects fused from the other views; not fused, it keeps its single-view estimates"
                    for v in sorted(unplaced)
                ),
            )
        estimate = dataclasses.replace(estimate, skipped_views=report.skipped_views)
        estimate, unfused, dissents = apply_support_policy(problem, estimate, options.support)
        report = dataclasses.replace(
            report,
            n_objects=len(problem.objects),
            detached=detached,
            attached=attached,
            fused=len(estimate.objects) - len(unfused),
            unfused=unfused,
            dissents=dissents,
            unplaced=tuple(sorted(unplaced)),
            **_groups_fields(problem) if unplaced else {},
        )
        solved = SolvedScene(problem, estimate, report, report.build_seconds + time.perf_counter() - t0)
        out.append(solved)
        if progress is not None:
            progress(solved)
    return out
