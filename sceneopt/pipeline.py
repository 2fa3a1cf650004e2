"""The main job: pose distributions in, solved scenes out.

1. the distributions come from a file or from any :class:`~eprogdr.sources.DistributionSource`
   (``distributions_from_source``: the simulator today, the network's estimator next; the
   pipeline does not know which);
2. ``build_problems`` (``sceneopt.frontend.problems``) validates them and builds every scene's
   problem once;
3. ``optimize_scenes`` solves each problem (``sceneopt.graph.solver``), re-associates
   (``sceneopt.frontend.reassociation``) and solves again when associations changed.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from eprogdr.distribution import DetectionDistribution
from eprogdr.sources import DistributionSource
from sceneopt.frontend.options import CAMERA_MODES, PipelineOptions
from sceneopt.frontend.problems import CameraPrior, SceneReport, build_problems, object_geometry
from sceneopt.frontend.reassociation import detection_mahalanobis, reassociate
from sceneopt.frontend.support import SupportPolicy, apply_support_policy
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
) -> list[DetectionDistribution]:
    """Every image's distributions from ``source`` (it picks its own detections), scenes and images
    in id order. The source is used only through the ``DistributionSource`` protocol."""
    if not isinstance(source, DistributionSource):
        raise TypeError(f"{type(source).__name__} has no distributions_for_image(record, detections)")
    out: list[DetectionDistribution] = []
    for sid in dataset.scene_ids(split) if scene_ids is None else scene_ids:
        scene = dataset.scene(split, sid)
        for im_id in sorted(scene.images):
            out.extend(source.distributions_for_image(scene.images[im_id], None))
    return out


@dataclass(frozen=True, eq=False)
class SolvedScene:
    """A solved scene: the (possibly re-associated) problem, its estimate and the wall time (s) of
    building and solving it."""

    problem: SceneProblem
    estimate: SceneEstimate
    report: SceneReport
    seconds: float


def optimize_scenes(
    problems: Sequence[SceneProblem],
    reports: Sequence[SceneReport],
    method: Method = "max-sum",
    solver_options: Any = None,
    options: PipelineOptions | None = None,
    progress: Callable[[SolvedScene], None] | None = None,
) -> list[SolvedScene]:
    """Solve every problem, re-associate, solve again when associations changed, then keep the
    objects that ``options.support`` accepts (the others are listed in the report and the notes).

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
        estimate = dataclasses.replace(estimate, skipped_views=report.skipped_views)
        estimate, dropped = apply_support_policy(estimate, options.support)
        report = dataclasses.replace(
            report,
            n_objects=len(problem.objects),
            detached=detached,
            attached=attached,
            kept=len(estimate.objects),
            dropped=dropped,
        )
        solved = SolvedScene(problem, estimate, report, report.build_seconds + time.perf_counter() - t0)
        out.append(solved)
        if progress is not None:
            progress(solved)
    return out
