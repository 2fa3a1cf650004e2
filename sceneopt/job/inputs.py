"""Everything ``sceneopt run`` reads, loaded and checked before any work, and its fingerprint.

:func:`load_inputs` reads the images (``sceneopt.inputs.images``), the object models, the estimator
(its objects checked against the models), the detector or the detections file (checked against the
images and the models), and resolves the camera mode. A bad input is an ``InputError`` naming the
file, field or argument, raised before the first detection.

:func:`input_files` lists every file a stage reads — the cameras file, every RGB and depth image,
``models_info.json`` and every mesh, the checkpoints, the detections file — so that a run started
again resumes only when none of them changed (``eprogdr.hashing.fingerprint``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from eprogdr.bop.detections import Detection
from eprogdr.bop.records import ObjectModel
from eprogdr.errors import InputError
from sceneopt.inputs.images import ImageSet, load_image_set

if TYPE_CHECKING:
    from eprogdr.estimator import Estimator

CAMERAS = ("auto", "known", "unknown")
DEMO = "demo"
DetectionSource = Literal["--detector", "--detections", "--gt-boxes"]


@dataclass(frozen=True, eq=False)
class RunInputs:
    """A run's inputs, loaded and checked.

    models_dir: the models folder (None for ``demo`` or a mapping). cameras: ``known`` | ``unknown``
    (``auto`` resolved).
    source: where the 2D boxes come from; detector: the built-in detector (``--detector``);
    detections: the boxes of this scene (``--detections`` or ``--gt-boxes``). estimator_file,
    detector_file, detections_file: the files behind them (None where given as objects). notes: what
    the user should read about the inputs (a mesh's guessed units, suggested symmetries).
    models_source: how ``--models`` named them (``demo``, a folder or a mesh file; None for a mapping).
    """

    images: ImageSet
    models: Mapping[int, ObjectModel]
    models_dir: Path | None
    cameras: str
    estimator: Estimator
    source: DetectionSource
    detector: Any = None
    detections: tuple[Detection, ...] | None = None
    estimator_file: Path | None = None
    detector_file: Path | None = None
    detections_file: Path | None = None
    notes: tuple[str, ...] = ()
    models_source: str | None = None


def load_inputs(
    images: str | Path | ImageSet,
    *,
    models: str | Path | Mapping[int, ObjectModel] | None,
    estimator: Any,
    detector: Any,
    detections: str | Path | Sequence[Detection] | None,
    gt_boxes: bool,
    cameras: str,
    device: str | None = None,
    num_samples: int | None = None,
) -> RunInputs:
    """Load and check a run's inputs (see the module docstring); ``sceneopt.run`` documents the
    arguments."""
    given = [
        name
        for name, on in (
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
    notes: list[str] = []
    model_map, models_dir = resolve_models(models, image_set, notes)
    mode = resolve_cameras(image_set, cameras)

    est_file: Path | None = None
    if isinstance(estimator, (str, Path)):
        est_file = estimator_path(estimator)
        est = load_estimator(estimator, model_map, models_dir, device=device, num_samples=num_samples)
    else:
        est = estimator
        est.check_models(model_map, models_dir)

    det_model = None
    det_file: Path | None = None
    boxes: list[Detection] | None = None
    if detections is not None:
        det_file, boxes = scene_detections(detections, image_set, model_map)
    elif gt_boxes:
        boxes = ground_truth_boxes(image_set, model_map)
    elif isinstance(detector, (str, Path)):
        det_file = detector_path(detector)
        det_model = load_detector(detector, model_map, device=device)
    else:
        det_model = detector
    return RunInputs(
        images=image_set,
        models=model_map,
        models_dir=models_dir,
        cameras=mode,
        estimator=est,
        source=given[0],  # type: ignore[arg-type]
        detector=det_model,
        detections=None if boxes is None else tuple(boxes),
        estimator_file=est_file,
        detector_file=det_file,
        detections_file=det_file if detections is not None else None,
        notes=tuple(notes),
        models_source=_models_source(models, models_dir),
    )


def _models_source(models: Any, models_dir: Path | None) -> str | None:
    if isinstance(models, (str, Path)):
        return str(models) if str(models) == DEMO else str(Path(models).resolve())
    return None if models_dir is None else str(models_dir.resolve())


def scene_detections(
    detections: str | Path | Sequence[Detection], images: ImageSet, models: Mapping[int, ObjectModel]
) -> tuple[Path | None, list[Detection]]:
    """(the file, this scene's detections) of a BOP/GDRNPP detections file or a list, checked.

    A file may cover a whole split: this scene's detections are used, the others' left alone.
    """
    from eprogdr.bop.detections import read_detections_json

    path: Path | None = None
    if isinstance(detections, (str, Path)):
        path = Path(detections)
        if not path.is_file():
            raise InputError("detections file not found", path=path, field="--detections")
        found = read_detections_json(path)
    else:
        found = list(detections)
    scenes = sorted({d.scene_id for d in found})
    mine = [d for d in found if d.scene_id == images.scene_id]
    if not mine and scenes:
        raise InputError(
            f"no detection of scene {images.scene_id} (the file has scenes {scenes})",
            path=path,
            field="scene_id",
        )
    check_detections(mine, images, models, path)
    return path, mine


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
            raise InputError(
                f"{where} (image {images.names[d.im_id]}): {e.detail}", path=source, field="bbox_est"
            ) from None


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


def resolve_cameras(images: ImageSet, cameras: str) -> str:
    """``auto`` → known when every image gives ``T_world_cam``; ``known`` needs them all."""
    if cameras not in CAMERAS:
        raise InputError(f"expected one of {list(CAMERAS)}, got {cameras!r}", field="--cameras")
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


def evaluation_models(images: ImageSet, models: Mapping[int, ObjectModel]) -> dict[int, ObjectModel]:
    """The models every score of these images uses, whichever ``--models`` the run was given.

    The BOP dataset's ``models_eval/`` above a BOP scene folder when it holds every object (what
    ``eprogdr eval`` scores against); else the run's models resampled densely
    (``eprogdr.bop.models.resample_for_evaluation``, how ``eprogdr synth`` writes ``models_eval/``).
    Raw meshes are never scored against: a box has 8 vertices, which breaks the nearest-point
    distance of ADD(-S).
    """
    from eprogdr.bop.models import MODELS_INFO, read_models, resample_for_evaluation

    root = images.dataset_root
    if root is not None and (root / "models_eval" / MODELS_INFO).is_file():
        found = read_models(root / "models_eval")
        if set(models) <= set(found):
            return {k: found[k] for k in models}
    return {k: resample_for_evaluation(m) for k, m in models.items()}


def input_files(inputs: RunInputs) -> list[Path | None]:
    """Every file a stage of the run reads, in a fixed order (see the module docstring)."""
    images = inputs.images
    files: list[Path | None] = [images.camera_file(), inputs.estimator_file, inputs.detector_file]
    files.append(inputs.detections_file)
    for i in images.im_ids:
        rec = images.records[i]
        files += [rec.rgb_path, rec.depth_path]
    if inputs.models_dir is not None:
        from eprogdr.bop.models import MODELS_INFO

        files.append(inputs.models_dir / MODELS_INFO)
    for obj_id in sorted(inputs.models):
        path = inputs.models[obj_id].path
        files.append(path if path is not None and path.is_file() else None)
    return files


# ------------------------------------------------------------------------- models and checkpoints


def resolve_models(
    models: str | Path | Mapping[int, ObjectModel] | None,
    images: ImageSet | None = None,
    notes: list[str] | None = None,
) -> tuple[dict[int, ObjectModel], Path | None]:
    """The object models and their folder: a BOP ``models/`` folder or one mesh file (read as
    ``eprogdr synth --models`` reads them: ``eprogdr.bop.models.read_model_source``), ``"demo"``
    (the built-in demo objects), a mapping, or None (the ``models/`` of the BOP dataset above a BOP
    scene folder). The folder is None for a mesh file (obj_id 1; its file is the model's ``path``).
    ``notes`` (when given) receives the lines the user should read: a mesh's guessed units, where its
    symmetries came from, or the symmetries its shape suggests."""
    from eprogdr.bop.models import MODELS_INFO, read_model_source

    if isinstance(models, Mapping):
        return dict(models), None
    if isinstance(models, str) and models == DEMO:
        from eprogdr.synth.objects import demo_objects

        return {m.obj_id: m for m in demo_objects()}, None
    if models is None:
        root = images.dataset_root if images is not None else None
        if root is None or not (root / "models" / MODELS_INFO).is_file():
            raise InputError(
                "give the object models: a BOP models folder (with models_info.json), a mesh file or 'demo'",
                field="--models",
            )
        path = root / "models"
    else:
        path = Path(models)
    source = read_model_source(path, field="--models")
    if notes is not None:
        notes.extend(source.notes)
    return source.models, source.folder


def estimator_path(ckpt: str | Path) -> Path:
    """The estimator checkpoint file of a path or a shipped name (``eprogdr.checkpoints.SHIPPED``)."""
    from eprogdr.checkpoints import ESTIMATOR, is_shipped_name, resolve

    path = resolve(ESTIMATOR, ckpt)
    if not path.is_file():
        if is_shipped_name(ESTIMATOR, ckpt):
            raise InputError(
                f"the {ckpt} estimator checkpoint is not in this installation; pass --estimator CHECKPOINT",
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
    """The detector checkpoint file of a path or a shipped name (``eprogdr.checkpoints.SHIPPED``)."""
    from eprogdr.checkpoints import DETECTOR, is_shipped_name, resolve

    path = resolve(DETECTOR, ckpt)
    if not path.is_file():
        if is_shipped_name(DETECTOR, ckpt):
            raise InputError(
                f"the {ckpt} detector checkpoint is not in this installation; pass --detector CHECKPOINT, "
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
