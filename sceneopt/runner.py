"""The whole job: a set of images in, an optimized scene out (``sceneopt run`` and ``sceneopt.run``).

This module only orchestrates the stages of ``sceneopt.job``, each reported through
``progress(stage, done, total)``:

1. **load** (``sceneopt.job.inputs``): the images, the object models, the estimator, the detector or
   the detections, the output folder (``eprogdr.output_paths.check_output``), all checked before any
   work;
2. **detect** and 3. **estimate** (``sceneopt.job.estimate``): 2D boxes per image, then one pose
   distribution per box (depth refinement where the image has depth);
4. **optimize** (``sceneopt.job.fuse``, shared with ``sceneopt optimize``): problems built once,
   solved, resumed;
5. **score** (when the images carry ground truth): single-view and multi-view BOP19 scores against
   the evaluation models (``sceneopt.job.inputs.evaluation_models``);
6. **write** (``sceneopt.job.outputs``): the run folder as one unit: ``detections.json``,
   ``distributions.npz``, ``single_view_results.csv``, ``results.csv``, ``scene.json``,
   ``scene.rrd``, ``scores.json``, then the manifest ``sceneopt_run.json`` last. The detections and
   the distributions are kept in ``.sceneopt-run/`` as soon as they exist, so a run stopped by Ctrl-C
   and started again with the same inputs (every file a stage reads, hashed) and options goes on
   from the last finished stage.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from eprogdr.bop.detections import Detection
from eprogdr.bop.records import ObjectModel
from eprogdr.bop.results import PoseEstimate
from eprogdr.distribution import DetectionDistribution, mode_estimates
from eprogdr.errors import InputError
from sceneopt.inputs.images import ImageSet
from sceneopt.job.estimate import Progress, depth_spread, detect_images, estimate_images
from sceneopt.job.fuse import optimize
from sceneopt.job.inputs import (
    CAMERAS,
    DEMO,
    RunInputs,
    check_detections,
    detector_path,
    estimator_path,
    evaluation_models,
    ground_truth_boxes,
    input_files,
    load_detector,
    load_estimator,
    load_inputs,
    resolve_cameras,
    resolve_models,
)
from sceneopt.job.outputs import (
    fused_estimates,
    score_pair,
    scores_json,
    scores_table,
    write_recording,
    write_run_folder,
)
from sceneopt.methods import check_method

if TYPE_CHECKING:
    from eprogdr.estimator import Estimator
    from eprogdr.metrics.evaluate import EvaluationScores
    from sceneopt.outputs.run_folder import RunFolder
    from sceneopt.pipeline import PipelineOptions, SolvedScene

__all__ = [
    "CAMERAS",
    "RUN_OUTPUTS",
    "STAGES",
    "Progress",
    "RunOptions",
    "RunResult",
    "check_detections",
    "detect_images",
    "detector_path",
    "estimator_path",
    "estimate_images",
    "ground_truth_boxes",
    "load_detector",
    "load_estimator",
    "optimize",
    "resolve_cameras",
    "resolve_models",
    "run",
    "score_pair",
    "scores_table",
    "visualize",
]

STAGES = ("load", "detect", "estimate", "optimize", "score", "write")
RUN_OUTPUTS = (
    "detections.json",
    "distributions.npz",
    "single_view_results.csv",
    "results.csv",
    "scene.json",
    "scene.rrd",
    "scores.json",
    "run_inputs.json",
)
DEPTH_SPREAD_WARNING = 0.3
"""A run without depth warns when the median 90 % depth interval of its distributions is wider than
this fraction of their depth (the shipped estimator's is metres at 0.7 m: ``docs/run.md``)."""


@dataclass(frozen=True)
class RunOptions:
    """Settings of :func:`run`.

    cameras: ``"known"`` (every image's ``T_world_cam``, fixed, or a prior where the image gives an
    uncertainty), ``"unknown"`` (RANSAC between views; images with a pose *and* an uncertainty become
    camera priors) or ``"auto"`` (known when every image gives ``T_world_cam``). method: the mixture
    factor (``max-sum``, ``max``, ``hybrid``, ``robust-gaussian``). min_views: support policy (an object
    is fused where at least this many views support it; elsewhere each view keeps its own estimate).
    min_score: detections below it are not estimated.
    num_samples: pose samples per detection (None: the estimator's default). use_depth: refine with
    the depth images where there are some. rrd: write ``scene.rrd``. viz_samples: samples drawn per
    detection in the recording. device: torch device (None: CUDA when available).
    """

    cameras: str = "auto"
    method: str = "max-sum"
    min_views: int = 2
    min_score: float = 0.0
    num_samples: int | None = None
    use_depth: bool = True
    rrd: bool = True
    viz_samples: int = 64
    device: str | None = None

    def __post_init__(self) -> None:
        if self.cameras not in CAMERAS:
            raise InputError(f"expected one of {list(CAMERAS)}, got {self.cameras!r}", field="--cameras")
        check_method(self.method, field="--method")
        if isinstance(self.min_views, bool) or not isinstance(self.min_views, int) or self.min_views < 1:
            raise InputError(f"expected an integer >= 1, got {self.min_views!r}", field="--min-views")
        if not (math.isfinite(self.min_score) and 0.0 <= self.min_score <= 1.0):
            raise InputError(f"expected a number in [0, 1], got {self.min_score!r}", field="--min-score")


@dataclass(frozen=True, eq=False)
class RunResult:
    """What :func:`run` produced.

    cameras: the camera mode used (``auto`` resolved). detections: every 2D detection; invalid: those
    for which the estimator found no valid pose. single_view: each distribution's mode in its own
    image; fused: the fused scene reprojected into every view (both BOP19 estimates, ``T_cam_obj``
    metres). seconds: wall time per stage. scores: ``{"single-view": ..., "multi-view": ...}`` when
    the images carry ground truth. out / files: the run folder and the files written there.
    """

    images: ImageSet
    models: Mapping[int, ObjectModel]
    cameras: str
    detections: tuple[Detection, ...]
    distributions: tuple[DetectionDistribution, ...]
    invalid: tuple[Detection, ...]
    solved: tuple[SolvedScene, ...]
    single_view: tuple[PoseEstimate, ...]
    fused: tuple[PoseEstimate, ...]
    seconds: Mapping[str, float]
    scores: Mapping[str, EvaluationScores] | None = None
    out: Path | None = None
    files: tuple[str, ...] = ()
    notes: tuple[str, ...] = field(default_factory=tuple)


# ------------------------------------------------------------------------------------- the run


def run(
    images: str | Path | ImageSet,
    *,
    models: str | Path | Mapping[int, ObjectModel] | None = None,
    estimator: str | Path | Estimator = DEMO,
    detector: str | Path | Any | None = None,
    detections: str | Path | Sequence[Detection] | None = None,
    gt_boxes: bool = False,
    out: str | Path | None = None,
    overwrite: bool = False,
    options: RunOptions | None = None,
    pipeline_options: PipelineOptions | None = None,
    progress: Progress | None = None,
) -> RunResult:
    """From a set of images to an optimized scene (the stages are in the module docstring).

    images: a BOP scene folder or a folder with ``cameras.json`` (or a loaded :class:`ImageSet`).
    models: a BOP models folder, ``"demo"``, a mapping, or None (the BOP dataset's ``models/``).
    estimator: a checkpoint path, ``"demo"`` or an ``Estimator``. Exactly one of detector (a checkpoint,
    ``"demo"`` or a ``Detector``), detections (a BOP/GDRNPP detections JSON, or a list) and gt_boxes.
    out: the run folder (None: nothing written). Raises InputError for bad input, before any work.
    """
    options = options or RunOptions()
    seconds: dict[str, float] = dict.fromkeys(STAGES, 0.0)
    t0 = time.perf_counter()
    inputs = load_inputs(
        images,
        models=models,
        estimator=estimator,
        detector=detector,
        detections=detections,
        gt_boxes=gt_boxes,
        cameras=options.cameras,
        device=options.device,
        num_samples=options.num_samples,
    )
    out_path = Path(out) if out is not None else None
    run_folder = (
        None if out_path is None else _open_run_folder(out_path, inputs, options, pipeline_options, overwrite)
    )
    seconds["load"] = time.perf_counter() - t0
    # The run folder is held (a lock) from here to its manifest, and given back on any exception.
    with run_folder if run_folder is not None else contextlib.nullcontext():
        return _run_stages(inputs, run_folder, out_path, options, pipeline_options, seconds, progress)


def _run_stages(
    inputs: RunInputs,
    run_folder: RunFolder | None,
    out_path: Path | None,
    options: RunOptions,
    pipeline_options: PipelineOptions | None,
    seconds: dict[str, float],
    progress: Progress | None,
) -> RunResult:
    """The stages after load (see the module docstring)."""
    from sceneopt.pipeline import PipelineOptions, SupportPolicy

    image_set = inputs.images
    t0 = time.perf_counter()
    kept = run_folder.read_stage("detect") if run_folder is not None else None
    if kept is not None:
        all_dets, det_seconds = kept
    elif inputs.detections is not None:
        all_dets, det_seconds = list(inputs.detections), {}
    else:
        all_dets, det_seconds = detect_images(inputs.detector, image_set, inputs.models, progress)
    if kept is None and run_folder is not None:
        run_folder.keep_stage("detect", det_seconds, detections=all_dets)
    if progress is not None:
        progress("detect", len(image_set.im_ids), len(image_set.im_ids))
    seconds["detect"] = time.perf_counter() - t0
    used = [d for d in all_dets if d.score >= options.min_score]

    t0 = time.perf_counter()
    kept = run_folder.read_stage("estimate") if run_folder is not None else None
    if kept is not None:
        dists, invalid, est_seconds = kept
    else:
        dists, invalid, est_seconds = estimate_images(
            inputs.estimator, image_set, used, use_depth=options.use_depth, progress=progress
        )
        if run_folder is not None:
            run_folder.keep_stage("estimate", est_seconds, distributions=dists, invalid=invalid)
    seconds["estimate"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    popts = dataclasses.replace(
        pipeline_options or PipelineOptions(), support=SupportPolicy(min_views=options.min_views)
    )
    solved = optimize(
        image_set.as_dataset(inputs.models),
        dists,
        split=image_set.split,
        cameras=inputs.cameras,
        method=options.method,
        options=popts,
        camera_priors=_camera_priors(image_set) if inputs.cameras == "unknown" else None,
        camera_covariances={(image_set.scene_id, i): c for i, c in image_set.camera_covariances.items()},
        run_folder=run_folder,
        progress=progress,
    )
    seconds["optimize"] = time.perf_counter() - t0

    image_seconds = {i: det_seconds.get(i, 0.0) + est_seconds.get(i, 0.0) for i in image_set.im_ids}
    single = mode_estimates(dists, image_seconds)
    fused = fused_estimates(solved, image_seconds)

    t0 = time.perf_counter()
    scores = None
    if image_set.has_ground_truth:
        scored = image_set.as_dataset(inputs.models, evaluation_models(image_set, inputs.models))
        scores = score_pair(scored, image_set.split, single, fused)
        if progress is not None:
            progress("score", 1, 1)
    seconds["score"] = time.perf_counter() - t0
    notes = _notes(inputs, options, dists, invalid, solved)

    t0 = time.perf_counter()
    files: list[str] = []
    if run_folder is not None:
        files = _write_outputs(
            run_folder, inputs, options, all_dets, dists, single, fused, solved, scores, notes
        )
    seconds["write"] = time.perf_counter() - t0
    return RunResult(
        images=image_set,
        models=inputs.models,
        cameras=inputs.cameras,
        detections=tuple(all_dets),
        distributions=tuple(dists),
        invalid=tuple(invalid),
        solved=tuple(solved),
        single_view=tuple(single),
        fused=tuple(fused),
        seconds=seconds,
        scores=scores,
        out=out_path,
        files=tuple(files),
        notes=tuple(notes),
    )


def _open_run_folder(
    out: Path,
    inputs: RunInputs,
    options: RunOptions,
    pipeline_options: PipelineOptions | None,
    overwrite: bool,
) -> RunFolder:
    """The output folder, checked before any work; its fingerprint covers every file a stage reads."""
    from eprogdr.hashing import fingerprint
    from eprogdr.output_paths import check_output
    from sceneopt.outputs.run_folder import STATE_DIR, RunFolder, resumable

    settings = {
        **dataclasses.asdict(options),
        "cameras": inputs.cameras,
        "source": inputs.source,
        "models": "demo" if inputs.models_dir is None else str(inputs.models_dir.resolve()),
        "pipeline": repr(pipeline_options),
    }
    if inputs.detections is not None and inputs.detections_file is None:
        settings["detections"] = [dataclasses.astuple(d) for d in inputs.detections]
    digest = fingerprint(input_files(inputs), settings)
    if (out / STATE_DIR).is_dir() and not resumable(out, digest) and not overwrite:
        raise InputError(
            "holds an unfinished run of other inputs or options (.sceneopt-run): an input file (an "
            "image, a depth image, a mesh, a checkpoint, the detections) or an option changed since it "
            "started; pass --overwrite to start it again, or choose another folder",
            path=out,
            field="--out",
        )
    check_output(
        out,
        kind="folder",
        inputs={
            "IMAGES": inputs.images.root,
            "--models": inputs.models_dir,
            "--estimator": inputs.estimator_file,
            "--detections" if inputs.detections_file is not None else "--detector": inputs.detector_file
            or inputs.detections_file,
        },
        dataset=inputs.images.dataset_root,
        overwrite=overwrite,
        existing_folder_ok=resumable(out, digest),
    )
    return RunFolder(out, digest, overwrite=overwrite, outputs=RUN_OUTPUTS)


def _camera_priors(images: ImageSet) -> dict:
    from sceneopt.frontend.problems import CameraPrior

    return {
        (images.scene_id, i): CameraPrior(images.records[i].camera.T_world_cam, c)
        for i, c in images.camera_covariances.items()
    }


def depth_note(rgb_only: Sequence[DetectionDistribution], n_detections: int) -> str | None:
    """The warning for detections estimated without depth whose depths along the ray are broad (their
    median 90 % interval wider than ``DEPTH_SPREAD_WARNING`` times their median depth), or None."""
    spread = depth_spread(rgb_only)
    if spread is None or spread[0] <= DEPTH_SPREAD_WARNING * spread[1]:
        return None
    return (
        f"no depth for {len(rgb_only)} of {n_detections} detections: from one RGB image the estimator "
        f"places an object along its viewing ray only within a median {spread[0]:.2f} m (90 % of the "
        f"pose samples) at a median depth of {spread[1]:.2f} m, so positions rest on the views' "
        "triangulation; give depth images (cameras.json 'depth') for metric positions (docs/run.md)"
    )


def _notes(
    inputs: RunInputs,
    options: RunOptions,
    dists: Sequence[DetectionDistribution],
    invalid: Sequence[Detection],
    solved: Sequence[SolvedScene],
) -> list[str]:
    """What the user should know about the result: left-out detections, an empty scene, broad depth
    without depth images, objects too few views support."""
    notes: list[str] = list(inputs.notes)
    if invalid:
        notes.append(f"{len(invalid)} detection(s) gave no valid pose and were left out")
    if not dists:
        notes.append("no detection gave a pose distribution: the scene is empty")
    recs = inputs.images.records
    rgb_only = [d for d in dists if not (options.use_depth and recs[d.im_id].depth_path is not None)]
    note = depth_note(rgb_only, len(dists))
    if note is not None:
        notes.append(note)
    for s in solved:
        n_fused, n_unfused = s.report.fused, len(s.report.unfused)
        if n_unfused >= 3 and n_unfused > n_fused:
            notes.append(
                f"scene {s.problem.scene_id}: {n_unfused} of {n_fused + n_unfused} objects are not fused: "
                f"fewer than {options.min_views} views (--min-views) support them, so every view keeps its "
                "own estimate (the views' distributions rarely agree: broad or wrong estimates, or views "
                "that share few objects)"
            )
    return notes


def _write_outputs(
    run_folder: RunFolder,
    inputs: RunInputs,
    options: RunOptions,
    all_dets: Sequence[Detection],
    dists: Sequence[DetectionDistribution],
    single: Sequence[PoseEstimate],
    fused: Sequence[PoseEstimate],
    solved: Sequence[SolvedScene],
    scores: Mapping[str, EvaluationScores] | None,
    notes: list[str],
) -> list[str]:
    from eprogdr.atomic_io import atomic_write_text
    from eprogdr.bop.detections import write_detections_json
    from eprogdr.bop.results import write_results_csv
    from eprogdr.distribution import save_distributions
    from sceneopt.outputs.export import save_scene_json
    from sceneopt.outputs.viz import VizOptions

    images = inputs.images

    def recording(path: Path) -> None:
        _, got = write_recording(
            path,
            solved,
            dataset=images.as_dataset(inputs.models),
            split=images.split,
            models=inputs.models,
            options=VizOptions(max_samples=options.viz_samples),
            detections=all_dets,
        )
        notes.extend(got)

    writers = {
        "detections.json": lambda p: write_detections_json(p, all_dets),
        "distributions.npz": lambda p: save_distributions(p, dists),
        "single_view_results.csv": lambda p: write_results_csv(p, single),
        "results.csv": lambda p: write_results_csv(p, fused),
        "scene.json": lambda p: save_scene_json(p, [s.estimate for s in solved]),
    }
    if options.rrd:
        writers["scene.rrd"] = recording
    if scores is not None:
        writers["scores.json"] = lambda p: atomic_write_text(p, scores_json(scores))
    # Where the run's images and models are, for what reads the run folder later (sceneopt next-view).
    where = {
        "images": str(images.root.resolve()),
        "models": inputs.models_source,
        "cameras": inputs.cameras,
    }
    writers["run_inputs.json"] = lambda p: atomic_write_text(p, json.dumps(where, indent=1) + "\n")
    return write_run_folder(run_folder, writers)


def visualize(
    result: RunResult,
    path: str | Path,
    *,
    viz_options: Any = None,
    notes: list[str] | None = None,
) -> Path:
    """Write a run's recording (images, detections' boxes, single-view samples, fused meshes, ground
    truth when the images carry it) to ``path``; open it with ``sceneopt view PATH``.

    viz_options: a ``VizOptions`` (None: the defaults). notes: if given, receives what could not be
    logged."""
    written, got = write_recording(
        path,
        result.solved,
        dataset=result.images.as_dataset(result.models),
        split=result.images.split,
        models=result.models,
        options=viz_options,
        detections=result.detections,
    )
    if notes is not None:
        notes.extend(got)
    return written
