"""The job's outputs: BOP19 estimates, scores, the one recording writer and the run folder's files.

``write_recording`` is the only place that writes a ``scene.rrd`` of solved scenes with the
ground truth beside them (``sceneopt run``, ``sceneopt optimize`` and ``sceneopt.visualize`` call
it); ``write_run_folder`` writes a run's files as one unit (``RunFolder.begin_outputs``, then each
file, then the manifest).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from eprogdr.bop.detections import Detection
from eprogdr.bop.records import ObjectModel
from eprogdr.bop.results import PoseEstimate

if TYPE_CHECKING:
    from eprogdr.metrics.evaluate import EvaluationScores
    from sceneopt.outputs.run_folder import RunFolder
    from sceneopt.outputs.viz import VizOptions
    from sceneopt.pipeline import SolvedScene

SCORED_METRICS = (
    ("AR", "ar"),
    ("AR_VSD", "ar_vsd"),
    ("AR_MSSD", "ar_mssd"),
    ("AR_MSPD", "ar_mspd"),
    ("ADD(-S) 0.1d", "add_s_01d"),
)


def fused_estimates(
    solved: Sequence[SolvedScene], image_seconds: Mapping[int, float] | None = None
) -> list[PoseEstimate]:
    """Every solved scene reprojected into its views (BOP19 rows). The time of each image is the
    scene's per-image share: its images' own seconds (``image_seconds``: im_id -> s, e.g. detection
    and estimation) plus the solve, over the number of views."""
    from sceneopt.outputs.export import scene_to_pose_estimates

    rows: list[PoseEstimate] = []
    for s in solved:
        n = max(1, len(s.problem.views))
        own = sum((image_seconds or {}).get(v.view_id, 0.0) for v in s.problem.views)
        rows.extend(scene_to_pose_estimates(s.estimate, s.problem, time=(own + s.seconds) / n))
    return rows


def score_pair(
    dataset: Any, split: str, single: Sequence[PoseEstimate], fused: Sequence[PoseEstimate]
) -> dict[str, EvaluationScores]:
    """BOP19 scores of the single-view and the fused estimates on the same targets (the dataset's
    ``eval_models``)."""
    from eprogdr.metrics.evaluate import evaluate

    return {
        "single-view": evaluate(dataset, split, list(single), progress=False),
        "multi-view": evaluate(dataset, split, list(fused), progress=False),
    }


def scores_table(scores: Mapping[str, EvaluationScores], title: str = "BOP19 scores"):
    """A rich table: one row per metric, single-view | multi-view | difference."""
    from rich.table import Table

    single, multi = scores["single-view"].overall, scores["multi-view"].overall
    table = Table(title=title)
    for col in ("metric", "single-view", "multi-view", "Δ"):
        table.add_column(col, justify="right" if col != "metric" else "left")
    for name, attr in SCORED_METRICS:
        a, b = getattr(single, attr), getattr(multi, attr)
        table.add_row(name, f"{a:.3f}", f"{b:.3f}", f"{b - a:+.3f}")
    table.caption = f"{single.n_targets} targets (ground-truth instances with visib_fract >= 0.1, per image)"
    return table


def detection_boxes(detections: Sequence[Detection]) -> dict[int, list[tuple[int, int, tuple, float]]]:
    """scene_id -> (view_id, obj_id, bbox, score) of every detection, for the recording."""
    out: dict[int, list[tuple[int, int, tuple, float]]] = {}
    for d in detections:
        out.setdefault(d.scene_id, []).append((d.im_id, d.obj_id, d.bbox, d.score))
    return out


def write_recording(
    path: str | Path,
    solved: Sequence[SolvedScene],
    *,
    dataset: Any,
    split: str,
    models: Mapping[int, ObjectModel],
    options: VizOptions | None = None,
    detections: Sequence[Detection] | None = None,
) -> tuple[Path, list[str]]:
    """Write the recording of solved scenes (images, boxes, samples, fused meshes, and the ground
    truth where ``dataset`` has it) to ``path``; returns it and the notes of what could not be logged.

    dataset: where each scene's images and ground truth are (``dataset.scene(split, scene_id)``).
    detections: the 2D boxes to draw on the images (all of them, those without a pose included).
    """
    from sceneopt.outputs.viz import VizOptions, ground_truth_in_estimate_frame, save_scenes_rrd

    gt = {
        s.problem.scene_id: ground_truth_in_estimate_frame(
            dataset.scene(split, s.problem.scene_id), s.estimate
        )
        for s in solved
    }
    notes: list[str] = []
    written = save_scenes_rrd(
        path,
        [(s.problem, s.estimate) for s in solved],
        models=models,
        options=options or VizOptions(),
        ground_truth=gt,
        notes=notes,
        boxes=None if detections is None else detection_boxes(detections),
    )
    return written, notes


def scores_json(scores: Mapping[str, EvaluationScores]) -> str:
    from eprogdr.metrics.evaluate import scores_to_json

    return json.dumps({k: scores_to_json(v) for k, v in scores.items()}, indent=1, sort_keys=True) + "\n"


def write_run_folder(run_folder: RunFolder, writers: Mapping[str, Callable[[Path], None]]) -> list[str]:
    """Write a run's files as one unit: the manifest goes, each ``writers[name](out / name)`` runs in
    order, then the manifest lists them (older outputs not written again are removed)."""
    run_folder.out.mkdir(parents=True, exist_ok=True)
    run_folder.begin_outputs()
    for name, write in writers.items():
        write(run_folder.out / name)
    run_folder.finish(list(writers))
    return list(writers)
