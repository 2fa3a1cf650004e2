"""The whole job: a set of images in, an optimized scene out (``sceneopt run`` and ``sceneopt.run``).

Stages, each reported through ``progress(stage, done, total)``:

1. **load**: the images (``sceneopt.inputs.images``), the object models, the estimator (its objects
   checked against the models), the detector or the detections file (checked against the images and
   the models), and the output folder (``eprogdr.output_paths.check_output``), all before any work;
2. **detect**: 2D boxes per image (the built-in detector, a BOP/GDRNPP detections file, or the
   ground-truth boxes);
3. **estimate**: one pose distribution per detection, batched over the detections of each image
   (``Estimator.predict``; depth refinement where the image has depth);
4. **optimize**: problems built once and solved (``sceneopt.pipeline``: association or RANSAC,
   mixture factors, re-association, support policy);
5. **score** (when the images carry ground truth): single-view and multi-view BOP19 scores;
6. **write**: the run folder as one unit (``sceneopt.outputs.run_folder``): ``detections.json``,
   ``distributions.npz``, ``single_view_results.csv``, ``results.csv``, ``scene.json``,
   ``scene.rrd``, ``scores.json``, then the manifest ``sceneopt_run.json`` last. The detections and
   the distributions are kept in ``.sceneopt-run/`` as soon as they exist, so a run stopped by Ctrl-C
   and started again with the same inputs and options goes on from the last finished stage.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from eprogdr.bop.detections import Detection
from eprogdr.bop.records import ObjectModel
from eprogdr.bop.results import PoseEstimate
from eprogdr.distribution import DetectionDistribution
from eprogdr.errors import InputError
from sceneopt.inputs.images import ImageSet, load_image_set
from sceneopt.methods import check_method

if TYPE_CHECKING:
    from eprogdr.estimator import Estimator
    from eprogdr.metrics.evaluate import EvaluationScores
    from sceneopt.pipeline import PipelineOptions, SolvedScene

DEMO = "demo"
CAMERAS = ("auto", "known", "unknown")
STAGES = ("load", "detect", "estimate", "optimize", "score", "write")
RUN_OUTPUTS = (
    "detections.json",
    "distributions.npz",
    "single_view_results.csv",
    "results.csv",
    "scene.json",
    "scene.rrd",
    "scores.json",
)
DEMO_DETECTOR_FILE = "demo_detector.pt"

Progress = Callable[[str, int, int], None]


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


# --------------------------------------------------------------------------------------- inputs


def resolve_models(
    models: str | Path | Mapping[int, ObjectModel] | None, images: ImageSet | None = None
) -> tuple[dict[int, ObjectModel], Path | None]:
    """The object models and their folder: a BOP ``models/`` folder, ``"demo"`` (the built-in demo
    objects), a mapping, or None (the ``models/`` of the BOP dataset above a BOP scene folder)."""
    from eprogdr.bop.models import MODELS_INFO, read_models

    if isinstance(models, Mapping):
        return dict(models), None
    if isinstance(models, str) and models == DEMO:
        from eprogdr.synth.objects import demo_objects

        return {m.obj_id: m for m in demo_objects()}, None
    if models is None:
        root = images.dataset_root if images is not None else None
        if root is None or not (root / "models" / MODELS_INFO).is_file():
            raise InputError(
                "give the object models: a BOP models folder (with models_info.json) or 'demo'",
                field="--models",
            )
        folder = root / "models"
    else:
        folder = Path(models)
    if not folder.is_dir():
        raise InputError(
            "expected a BOP models folder (models_info.json and the meshes)", path=folder, field="--models"
        )
    if not (folder / MODELS_INFO).is_file():
        raise InputError(f"no {MODELS_INFO} in the models folder", path=folder, field="--models")
    return read_models(folder), folder


def _packaged(name: str) -> Path:
    return Path(str(resources.files("eprogdr.checkpoints") / name))


def estimator_path(ckpt: str | Path) -> Path:
    from eprogdr.estimator import resolve_checkpoint

    path = resolve_checkpoint(ckpt)
    if not path.is_file():
        if isinstance(ckpt, str) and ckpt == DEMO:
            raise InputError(
                "the demo estimator checkpoint is not in this installation; pass --estimator CHECKPOINT",
                path=path,
                field="--estimator",
            )
        raise InputError("estimator checkpoint not found", path=path, field="--estimator")
    return path


def load_estimator(
    ckpt: str | Path,
    models: Mapping[int, ObjectModel],
    models_where: str | Path | None = None,
    *,
    device: str | None = None,
    num_samples: int | None = None,
) -> Estimator:
    """The estimator of a checkpoint (or ``"demo"``), refused unless trained for exactly ``models``."""
    from eprogdr.estimator import Estimator, EstimatorOptions

    path = estimator_path(ckpt)
    options = EstimatorOptions() if num_samples is None else EstimatorOptions(num_samples=num_samples)
    est = Estimator.from_checkpoint(
        ckpt if ckpt == DEMO else path, device=device, options=options, models=dict(models)
    )
    try:
        est.check_models(models, models_where)
    except InputError as e:
        raise InputError(f"{e.detail} (estimator {path})", path=e.path, field="--models") from None
    return est


def detector_path(ckpt: str | Path) -> Path:
    path = _packaged(DEMO_DETECTOR_FILE) if isinstance(ckpt, str) and ckpt == DEMO else Path(ckpt)
    if not path.is_file():
        if isinstance(ckpt, str) and ckpt == DEMO:
            raise InputError(
                "the demo detector checkpoint is not in this installation; pass --detector CHECKPOINT, "
                "--detections FILE or --gt-boxes",
                path=path,
                field="--detector",
            )
        raise InputError("detector checkpoint not found", path=path, field="--detector")
    return path


def load_detector(ckpt: str | Path, models: Mapping[int, ObjectModel], *, device: str | None = None) -> Any:
    """The built-in detector of a checkpoint (or ``"demo"``); its objects must have models."""
    try:
        from eprogdr.detector import Detector
    except ImportError:
        raise InputError(
            "the built-in detector (eprogdr.detector) is not in this installation; pass --detections FILE "
            "(BOP/GDRNPP detections JSON) or --gt-boxes",
            field="--detector",
        ) from None
    path = detector_path(ckpt)
    det = Detector.from_checkpoint(ckpt if ckpt == DEMO else path, device=device)
    ids = sorted(int(o) for o in det.obj_ids)
    extra = sorted(set(ids) - set(models))
    if extra:
        raise InputError(
            f"the detector was trained for objects {ids}, the models are {sorted(models)} "
            f"(no model for {extra})",
            path=path,
            field="--detector",
        )
    return det


def check_detections(
    detections: Sequence[Detection],
    images: ImageSet,
    models: Mapping[int, ObjectModel],
    source: Path | None = None,
) -> None:
    """Every detection names an image of the set, an object with a model, and a box on the image."""
    from eprogdr.bop.images import read_image_size
    from eprogdr.data.crop import check_box_in_image

    position: dict[tuple[int, int], int] = {}
    sizes: dict[int, tuple[int, int]] = {}
    for d in detections:
        key = (d.scene_id, d.im_id)
        k = position.get(key, 0)
        position[key] = k + 1
        where = f"{d.scene_id}/{d.im_id}, detection {k}"
        if d.scene_id != images.scene_id or d.im_id not in images.records:
            raise InputError(
                f"{where}: no such image (the images are scene {images.scene_id}, im_ids {images.im_ids})",
                path=source,
                field="scene_id/im_id",
            )
        if d.obj_id not in models:
            raise InputError(
                f"{where}: obj_id {d.obj_id} is not among the models {sorted(models)}",
                path=source,
                field="obj_id",
            )
        if d.im_id not in sizes:
            sizes[d.im_id] = read_image_size(images.records[d.im_id].rgb_path)
        try:
            check_box_in_image(np.asarray(d.bbox), sizes[d.im_id], field="bbox_est")
        except InputError as e:
            raise InputError(f"{where}: {e.detail}", path=source, field="bbox_est") from None


def ground_truth_boxes(images: ImageSet, models: Mapping[int, ObjectModel]) -> list[Detection]:
    """One detection per ground-truth instance with ``visib_fract >= 0.1`` (its amodal box, score 1)."""
    from eprogdr.estimator.dataset_predict import ground_truth_detections

    if not images.has_ground_truth:
        raise InputError(
            "ground-truth boxes need a BOP scene folder with scene_gt.json and scene_gt_info.json",
            path=images.root,
            field="--gt-boxes",
        )
    return [d for i in images.im_ids for d in ground_truth_detections(images.records[i], list(models))]


# ----------------------------------------------------------------------------------- the stages


def detect_images(
    detector: Any, images: ImageSet, models: Mapping[int, ObjectModel], progress: Progress | None = None
) -> tuple[list[Detection], dict[int, float]]:
    """The detector's boxes on every image (objects with a model only) and the seconds per image."""
    from eprogdr.bop.images import read_rgb

    out: list[Detection] = []
    seconds: dict[int, float] = {}
    for n, im_id in enumerate(images.im_ids):
        rgb = read_rgb(images.records[im_id].rgb_path)
        t0 = time.perf_counter()
        dets = detector.detect(rgb, scene_id=images.scene_id, im_id=im_id)
        seconds[im_id] = time.perf_counter() - t0
        out.extend(d for d in dets if d.obj_id in models)
        if progress is not None:
            progress("detect", n + 1, len(images.im_ids))
    return out, seconds


def estimate_images(
    estimator: Estimator,
    images: ImageSet,
    detections: Sequence[Detection],
    *,
    use_depth: bool = True,
    progress: Progress | None = None,
) -> tuple[list[DetectionDistribution], list[Detection], dict[int, float]]:
    """(distributions, detections without a valid pose, estimator seconds per image), batched over the
    detections of each image (depth refinement where the image has depth and ``use_depth``)."""
    from eprogdr.bop.dataset import load_depth
    from eprogdr.bop.images import read_rgb

    by_image: dict[int, list[Detection]] = {}
    for d in detections:
        by_image.setdefault(d.im_id, []).append(d)
    dists: list[DetectionDistribution] = []
    invalid: list[Detection] = []
    seconds: dict[int, float] = {}
    for n, im_id in enumerate(images.im_ids):
        dets = by_image.get(im_id, [])
        rec = images.records[im_id]
        if dets:
            rgb = read_rgb(rec.rgb_path)
            depth = load_depth(rec) if use_depth and rec.depth_path is not None else None
            t0 = time.perf_counter()
            out = estimator.predict(rgb, rec.camera.K, dets, depth)
            seconds[im_id] = time.perf_counter() - t0
            for det, dist in zip(dets, out, strict=True):
                if dist is None:
                    invalid.append(det)
                else:
                    dists.append(DetectionDistribution(images.scene_id, im_id, dist))
        if progress is not None:
            progress("estimate", n + 1, len(images.im_ids))
    return dists, invalid, seconds


def resolve_cameras(images: ImageSet, cameras: str) -> str:
    """``auto`` → known when every image gives ``T_world_cam``; ``known`` needs them all."""
    if cameras == "auto":
        return "known" if images.all_cameras_posed else "unknown"
    if cameras == "known" and not images.all_cameras_posed:
        first = next(i for i in images.im_ids if images.records[i].camera.T_world_cam is None)
        fld = "cam_R_w2c" if images.kind == "bop" else "T_world_cam"
        raise InputError(
            f"--cameras known needs every image's camera pose; {images.names[first]} has none "
            "(use --cameras unknown)",
            path=images.camera_file(),
            field=fld,
        )
    return cameras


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
    solved: Mapping[int, tuple[Any, float]] | None = None,
    on_solved: Callable[[SolvedScene], None] | None = None,
) -> list[SolvedScene]:
    """Fuse pose distributions per scene: ``build_problems`` then ``optimize_scenes``.

    dataset: a ``BopDataset`` or an ``ImageSet.as_dataset(models)``. cameras: ``known`` | ``unknown``.
    camera_priors: (scene_id, im_id) -> ``CameraPrior`` (unknown cameras). camera_covariances:
    (scene_id, im_id) -> (6, 6): known cameras become priors with these covariances instead of fixed.
    solved: scene_id -> (estimate, seconds) of scenes solved before (kept as they are, e.g. on
    resume). on_solved: called after each newly solved scene.
    """
    from sceneopt.pipeline import SolvedScene, build_problems, optimize_scenes

    problems, reports = build_problems(
        dataset, split, distributions, cameras, options, camera_priors=camera_priors, scene_ids=scene_ids
    )
    if cameras == "known" and camera_covariances:
        problems = [
            dataclasses.replace(
                p,
                views=tuple(
                    dataclasses.replace(v, prior_covariance=camera_covariances[(p.scene_id, v.view_id)])
                    if (p.scene_id, v.view_id) in camera_covariances
                    else v
                    for v in p.views
                ),
            )
            for p in problems
        ]
    solved = solved or {}
    todo = [(p, r) for p, r in zip(problems, reports, strict=True) if p.scene_id not in solved]
    fresh = optimize_scenes(
        [p for p, _ in todo], [r for _, r in todo], method=method, options=options, progress=on_solved
    )
    by_id = {s.problem.scene_id: s for s in fresh}
    return [
        by_id[p.scene_id]
        if p.scene_id in by_id
        else SolvedScene(p, solved[p.scene_id][0], r, solved[p.scene_id][1])
        for p, r in zip(problems, reports, strict=True)
    ]


def score_pair(
    dataset: Any, split: str, single: Sequence[PoseEstimate], fused: Sequence[PoseEstimate]
) -> dict[str, EvaluationScores]:
    """BOP19 scores of the single-view and the fused estimates on the same targets."""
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
    for name, attr in (
        ("AR", "ar"),
        ("AR_VSD", "ar_vsd"),
        ("AR_MSSD", "ar_mssd"),
        ("AR_MSPD", "ar_mspd"),
        ("ADD(-S) 0.1d", "add_s_01d"),
    ):
        a, b = getattr(single, attr), getattr(multi, attr)
        table.add_row(name, f"{a:.3f}", f"{b:.3f}", f"{b - a:+.3f}")
    table.caption = f"{single.n_targets} targets (ground-truth instances with visib_fract >= 0.1, per image)"
    return table


# ------------------------------------------------------------------------------------- the run


def _sha256_files(paths: Iterable[Path | None], settings: Mapping[str, Any]) -> str:
    h = hashlib.sha256()
    for p in paths:
        if p is None:
            h.update(b"-")
            continue
        h.update(str(p.name).encode())
        with open(p, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    h.update(json.dumps(settings, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def _read_stage(state: Path, name: str):
    """(detections, distributions, invalid, seconds) a stage kept in the state folder, or None."""
    from eprogdr.bop.detections import read_detections_json
    from eprogdr.distribution import load_distributions

    meta = state / f"{name}.meta.json"
    try:
        info = json.loads(meta.read_text(encoding="utf-8"))
        seconds = {int(k): float(v) for k, v in info["seconds"].items()}
        if name == "detect":
            return read_detections_json(state / "detections.json"), seconds
        return (
            load_distributions(state / "distributions.npz"),
            read_detections_json(state / "invalid.json"),
            seconds,
        )
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _keep_stage(state: Path, name: str, seconds: Mapping[int, float], **files) -> None:
    from eprogdr.atomic_io import atomic_write_text
    from eprogdr.bop.detections import write_detections_json
    from eprogdr.distribution import save_distributions

    for fname, value in files.items():
        if fname == "distributions":
            save_distributions(state / "distributions.npz", value)
        else:
            write_detections_json(state / f"{fname}.json", value)
    # The meta last: it marks the stage finished.
    atomic_write_text(state / f"{name}.meta.json", json.dumps({"seconds": dict(seconds)}) + "\n")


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
    from sceneopt.outputs.run_folder import RunFolder, resumable
    from sceneopt.pipeline import PipelineOptions, SupportPolicy

    options = options or RunOptions()
    seconds: dict[str, float] = dict.fromkeys(STAGES, 0.0)
    t_load = time.perf_counter()
    given = [
        x
        for x, on in (
            ("--detector", detector is not None),
            ("--detections", detections is not None),
            ("--gt-boxes", gt_boxes),
        )
        if on
    ]
    if len(given) != 1:
        raise InputError(
            "give exactly one of --detector, --detections and --gt-boxes"
            + (f" (got {', '.join(given)})" if given else ""),
            field="--detector",
        )
    image_set = images if isinstance(images, ImageSet) else load_image_set(images)
    model_map, models_dir = resolve_models(models, image_set)
    cameras = resolve_cameras(image_set, options.cameras)

    # The estimator, checked against the models.
    est_file: Path | None = None
    if isinstance(estimator, (str, Path)):
        est_file = estimator_path(estimator)
        est = load_estimator(
            estimator, model_map, models_dir, device=options.device, num_samples=options.num_samples
        )
    else:
        est = estimator
        est.check_models(model_map, models_dir)

    # The detections' source, checked against the images and the models.
    det_file: Path | None = None
    det_model = None
    file_dets: list[Detection] | None = None
    if detections is not None:
        from eprogdr.bop.detections import read_detections_json

        if isinstance(detections, (str, Path)):
            det_file = Path(detections)
            if not det_file.is_file():
                raise InputError("detections file not found", path=det_file, field="--detections")
            file_dets = read_detections_json(det_file)
        else:
            file_dets = list(detections)
        # A file may cover a whole split: this scene's detections are used, the others' left alone.
        scenes = sorted({d.scene_id for d in file_dets})
        file_dets = [d for d in file_dets if d.scene_id == image_set.scene_id]
        if not file_dets and scenes:
            raise InputError(
                f"no detection of scene {image_set.scene_id} (the file has scenes {scenes})",
                path=det_file,
                field="scene_id",
            )
        check_detections(file_dets, image_set, model_map, det_file)
    elif gt_boxes:
        file_dets = ground_truth_boxes(image_set, model_map)
    elif isinstance(detector, (str, Path)):
        det_file = detector_path(detector)
        det_model = load_detector(detector, model_map, device=options.device)
    else:
        det_model = detector

    # The output folder, before any work.
    run_folder: RunFolder | None = None
    out_path = Path(out) if out is not None else None
    if out_path is not None:
        from eprogdr.output_paths import check_output

        inputs = {
            "IMAGES": image_set.root,
            "--models": models_dir,
            "--estimator": est_file,
            "--detections" if detections is not None else "--detector": det_file,
        }
        settings = {
            **dataclasses.asdict(options),
            "cameras": cameras,
            "source": given[0],
            "pipeline": repr(pipeline_options),
        }
        hashed = [image_set.camera_file(), est_file, det_file]
        hashed += [image_set.records[i].rgb_path for i in image_set.im_ids]
        if models_dir is not None:
            hashed.append(models_dir / "models_info.json")
        if file_dets is not None and det_file is None:
            settings["detections"] = [dataclasses.astuple(d) for d in file_dets]
        fingerprint = _sha256_files(hashed, settings)
        check_output(
            out_path,
            kind="folder",
            inputs=inputs,
            dataset=image_set.dataset_root,
            overwrite=overwrite,
            existing_folder_ok=resumable(out_path, fingerprint),
        )
        run_folder = RunFolder(out_path, fingerprint, overwrite=overwrite, outputs=RUN_OUTPUTS)
    seconds["load"] = time.perf_counter() - t_load

    # detect
    t0 = time.perf_counter()
    kept = _read_stage(run_folder.state, "detect") if run_folder is not None else None
    if kept is not None:
        all_dets, det_seconds = kept
    elif file_dets is not None:
        all_dets, det_seconds = file_dets, {}
    else:
        all_dets, det_seconds = detect_images(det_model, image_set, model_map, progress)
    if run_folder is not None and kept is None:
        _keep_stage(run_folder.state, "detect", det_seconds, detections=all_dets)
    if progress is not None:
        progress("detect", len(image_set.im_ids), len(image_set.im_ids))
    seconds["detect"] = time.perf_counter() - t0
    used = [d for d in all_dets if d.score >= options.min_score]

    # estimate
    t0 = time.perf_counter()
    kept = _read_stage(run_folder.state, "estimate") if run_folder is not None else None
    if kept is not None:
        dists, invalid, est_seconds = kept
    else:
        dists, invalid, est_seconds = estimate_images(
            est, image_set, used, use_depth=options.use_depth, progress=progress
        )
        if run_folder is not None:
            _keep_stage(run_folder.state, "estimate", est_seconds, distributions=dists, invalid=invalid)
    seconds["estimate"] = time.perf_counter() - t0

    # optimize
    t0 = time.perf_counter()
    dataset = image_set.as_dataset(model_map)
    popts = pipeline_options or PipelineOptions()
    popts = dataclasses.replace(popts, support=SupportPolicy(min_views=options.min_views))
    from sceneopt.frontend.problems import CameraPrior

    sid = image_set.scene_id
    covs = {(sid, i): c for i, c in image_set.camera_covariances.items()}
    priors = None
    if cameras == "unknown":
        priors = {
            (sid, i): CameraPrior(image_set.records[i].camera.T_world_cam, c)
            for i, c in image_set.camera_covariances.items()
        }
    done = {}
    if run_folder is not None:
        f = run_folder.finished(sid)
        if f is not None:
            done[sid] = f
    on_solved = None
    if run_folder is not None:
        on_solved = lambda s: run_folder.save_scene(s.estimate, s.seconds)  # noqa: E731
    solved = optimize(
        dataset,
        dists,
        split=image_set.split,
        cameras=cameras,
        method=options.method,
        options=popts,
        camera_priors=priors,
        camera_covariances=covs,
        solved=done,
        on_solved=on_solved,
    )
    if progress is not None:
        progress("optimize", 1, 1)
    seconds["optimize"] = time.perf_counter() - t0

    # BOP19 estimates: single-view modes with their image's time; the fused scene in every view.
    from sceneopt.outputs.export import scene_to_pose_estimates

    def image_time(i: int) -> float:
        return det_seconds.get(i, 0.0) + est_seconds.get(i, 0.0)

    single = [
        PoseEstimate(
            d.scene_id,
            d.im_id,
            d.distribution.obj_id,
            d.distribution.score,
            d.distribution.mode,
            image_time(d.im_id),
        )
        for d in dists
    ]
    fused: list[PoseEstimate] = []
    for s in solved:
        n = max(1, len(image_set.im_ids))
        per_image = (sum(image_time(i) for i in image_set.im_ids) + s.seconds) / n
        fused.extend(scene_to_pose_estimates(s.estimate, s.problem, time=per_image))

    # score
    t0 = time.perf_counter()
    scores = None
    notes: list[str] = []
    if image_set.has_ground_truth:
        eval_models = model_map
        if image_set.dataset_root is not None and models_dir == image_set.dataset_root / "models":
            from eprogdr.bop.models import MODELS_INFO, read_models

            if (image_set.dataset_root / "models_eval" / MODELS_INFO).is_file():
                eval_models = read_models(image_set.dataset_root / "models_eval")
        scores = score_pair(image_set.as_dataset(model_map, eval_models), image_set.split, single, fused)
    if progress is not None:
        progress("score", 1, 1)
    seconds["score"] = time.perf_counter() - t0
    if invalid:
        notes.append(f"{len(invalid)} detection(s) gave no valid pose and were left out")
    if not dists:
        notes.append("no detection gave a pose distribution: the scene is empty")
    for s in solved:
        n_fused, n_unfused = s.report.fused, len(s.report.unfused)
        if n_unfused >= 3 and n_unfused > n_fused:
            notes.append(
                f"scene {s.problem.scene_id}: {n_unfused} of {n_fused + n_unfused} objects are not fused: "
                f"fewer than {options.min_views} views (--min-views) support them, so every view keeps its "
                "own estimate (the views' distributions rarely agree: broad or wrong estimates, or views "
                "that share few objects)"
            )

    # write
    t0 = time.perf_counter()
    files: list[str] = []
    if run_folder is not None and out_path is not None:
        files = _write_outputs(
            run_folder,
            out_path,
            image_set,
            model_map,
            all_dets,
            dists,
            single,
            fused,
            solved,
            scores,
            options,
            notes,
        )
    seconds["write"] = time.perf_counter() - t0
    return RunResult(
        images=image_set,
        models=model_map,
        cameras=cameras,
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


def rrd_boxes(detections: Sequence[Detection]) -> dict[int, list[tuple[int, int, tuple, float]]]:
    """scene_id -> (view_id, obj_id, bbox, score) of every detection, for the recording."""
    out: dict[int, list[tuple[int, int, tuple, float]]] = {}
    for d in detections:
        out.setdefault(d.scene_id, []).append((d.im_id, d.obj_id, d.bbox, d.score))
    return out


def visualize(
    result: RunResult,
    path: str | Path,
    *,
    viz_options: Any = None,
    notes: list[str] | None = None,
) -> Path:
    """Write a run's recording (images, detections' boxes, single-view samples, fused meshes, ground
    truth when the images carry it) to ``path``; open it with ``sceneopt view PATH``."""
    from sceneopt.outputs.viz import VizOptions, ground_truth_in_estimate_frame, save_scenes_rrd

    scene = result.images.as_dataset(result.models).scene(result.images.split, result.images.scene_id)
    gt = {s.problem.scene_id: ground_truth_in_estimate_frame(scene, s.estimate) for s in result.solved}
    return save_scenes_rrd(
        path,
        [(s.problem, s.estimate) for s in result.solved],
        models=result.models,
        options=viz_options or VizOptions(),
        ground_truth=gt,
        notes=notes,
        boxes=rrd_boxes(result.detections),
    )


def _write_outputs(
    run_folder,
    out: Path,
    images: ImageSet,
    models,
    all_dets,
    dists,
    single,
    fused,
    solved,
    scores,
    options: RunOptions,
    notes: list[str],
) -> list[str]:
    from eprogdr.bop.detections import write_detections_json
    from eprogdr.bop.results import write_results_csv
    from eprogdr.distribution import save_distributions
    from sceneopt.outputs.export import save_scene_json

    out.mkdir(parents=True, exist_ok=True)
    run_folder.begin_outputs()
    write_detections_json(out / "detections.json", all_dets)
    save_distributions(out / "distributions.npz", dists)
    write_results_csv(out / "single_view_results.csv", single)
    write_results_csv(out / "results.csv", fused)
    save_scene_json(out / "scene.json", [s.estimate for s in solved])
    files = ["detections.json", "distributions.npz", "single_view_results.csv", "results.csv", "scene.json"]
    if options.rrd:
        from sceneopt.outputs.viz import VizOptions, ground_truth_in_estimate_frame, save_scenes_rrd

        scene = images.as_dataset(models).scene(images.split, images.scene_id)
        gt = {s.problem.scene_id: ground_truth_in_estimate_frame(scene, s.estimate) for s in solved}
        viz_notes: list[str] = []
        save_scenes_rrd(
            out / "scene.rrd",
            [(s.problem, s.estimate) for s in solved],
            models=models,
            options=VizOptions(max_samples=options.viz_samples),
            ground_truth=gt,
            notes=viz_notes,
            boxes=rrd_boxes(all_dets),
        )
        notes.extend(viz_notes)
        files.append("scene.rrd")
    if scores is not None:
        from eprogdr.atomic_io import atomic_write_text
        from eprogdr.metrics.evaluate import scores_to_json

        doc = {k: scores_to_json(v) for k, v in scores.items()}
        atomic_write_text(out / "scores.json", json.dumps(doc, indent=1, sort_keys=True) + "\n")
        files.append("scores.json")
    run_folder.finish(files)
    return files
