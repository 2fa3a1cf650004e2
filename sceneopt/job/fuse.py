"""The optimize stage, shared by ``sceneopt run`` and ``sceneopt optimize``: build, solve, resume.

Every problem is built (and the distributions validated) before the first solve, so bad input fails
fast; scenes an earlier start of the same run solved (``RunFolder.finished``) are kept as they are,
and each newly solved scene is saved at once (``RunFolder.save_scene``), so a run stopped half-way
solves only the rest when started again. Progress is reported as ``progress("build" | "optimize",
done, total)``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from eprogdr.distribution import DetectionDistribution

if TYPE_CHECKING:
    from sceneopt.outputs.run_folder import RunFolder
    from sceneopt.pipeline import PipelineOptions, SolvedScene

Progress = Callable[[str, int, int], None]


def optimize(
    dataset: Any,
    distributions: Sequence[DetectionDistribution],
    *,
    split: str = "test",
    cameras: str = "known",
    method: str = "max-sum",
    options: PipelineOptions | None = None,
    camera_priors: Mapping[tuple[int, int], Any] | None = None,
    camera_covariances: Mapping[tuple[int, int], np.ndarray] | None = None,
    scene_ids: Sequence[int] | None = None,
    source: Path | None = None,
    run_folder: RunFolder | None = None,
    progress: Progress | None = None,
) -> list[SolvedScene]:
    """Fuse pose distributions per scene: ``build_problems`` then ``optimize_scenes``.

    dataset: a ``BopDataset`` or an ``ImageSet.as_dataset(models)``. cameras: ``known`` | ``unknown``.
    camera_priors: (scene_id, im_id) -> ``CameraPrior`` (unknown cameras). camera_covariances:
    (scene_id, im_id) -> (6, 6): known cameras become priors with these covariances instead of fixed.
    source: the distribution file, named in errors. run_folder: where finished scenes are kept and
    resumed from (None: nothing kept).
    """
    from sceneopt.pipeline import SolvedScene, build_problems, optimize_scenes

    present = {d.scene_id for d in distributions}
    wanted = sorted(present if scene_ids is None else present & set(scene_ids))
    built = 0

    def on_built(_report) -> None:
        nonlocal built
        built += 1
        if progress is not None:
            progress("build", built, len(wanted))

    problems, reports = build_problems(
        dataset,
        split,
        distributions,
        cameras,
        options,
        source=source,
        camera_priors=camera_priors,
        scene_ids=wanted,
        progress=on_built,
    )
    if cameras == "known" and camera_covariances:
        problems = [_with_camera_priors(p, camera_covariances) for p in problems]
    done = {}
    if run_folder is not None:
        done = {p.scene_id: run_folder.finished(p.scene_id) for p in problems}
        done = {k: v for k, v in done.items() if v is not None}
    todo = [(p, r) for p, r in zip(problems, reports, strict=True) if p.scene_id not in done]
    solved_count = len(problems) - len(todo)
    if progress is not None:
        progress("optimize", solved_count, len(problems))

    def on_solved(s: SolvedScene) -> None:
        nonlocal solved_count
        if run_folder is not None:
            run_folder.save_scene(s.estimate, s.seconds)
        solved_count += 1
        if progress is not None:
            progress("optimize", solved_count, len(problems))

    fresh = optimize_scenes(
        [p for p, _ in todo], [r for _, r in todo], method=method, options=options, progress=on_solved
    )
    by_id = {s.problem.scene_id: s for s in fresh}
    return [
        by_id[p.scene_id]
        if p.scene_id in by_id
        else SolvedScene(p, done[p.scene_id][0], r, done[p.scene_id][1])
        for p, r in zip(problems, reports, strict=True)
    ]


def _with_camera_priors(problem, covariances: Mapping[tuple[int, int], np.ndarray]):
    """Known cameras with a covariance become priors (instead of fixed) in ``problem``."""
    views = tuple(
        dataclasses.replace(v, prior_covariance=covariances[(problem.scene_id, v.view_id)])
        if (problem.scene_id, v.view_id) in covariances
        else v
        for v in problem.views
    )
    return dataclasses.replace(problem, views=views)
