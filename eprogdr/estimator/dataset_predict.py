"""Running the estimator over a BOP split: ground-truth or file detections in, distributions and BOP19
results (the modes, with per-image inference times) out."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eprogdr.bop.dataset import BopDataset, load_depth, load_image_size, load_rgb
from eprogdr.bop.detections import Detection
from eprogdr.bop.records import GTInstance, ImageRecord
from eprogdr.bop.results import PoseEstimate
from eprogdr.data.roi_dataset import clip_box
from eprogdr.distribution import DetectionDistribution, mode_estimates
from eprogdr.errors import InputError
from eprogdr.estimator.estimator import Estimator
from eprogdr.geometry import check_intrinsics

GT_MIN_VISIB_FRACT = 0.1
"""Ground-truth boxes are made for instances at least this visible (BOP19's target definition)."""


def ground_truth_instances(record: ImageRecord, obj_ids: Sequence[int] | None = None) -> list[GTInstance]:
    """The GT instances that get a box (visib_fract >= ``GT_MIN_VISIB_FRACT``, of ``obj_ids`` when given),
    in the order of :func:`ground_truth_detections`; InputError without scene_gt_info.json."""
    out = []
    for g in record.gt:
        if g.info is None:
            raise InputError(
                f"scene {record.scene_id} im_id {record.im_id}: ground-truth boxes need scene_gt_info.json",
                field="detections",
            )
        if g.info.visib_fract >= GT_MIN_VISIB_FRACT and (obj_ids is None or g.obj_id in obj_ids):
            out.append(g)
    return out


def ground_truth_detections(record: ImageRecord, obj_ids: Sequence[int] | None = None) -> list[Detection]:
    """One detection per sufficiently visible GT instance (:func:`ground_truth_instances`): its amodal box
    clipped to the image, score 1."""
    W, H = load_image_size(record)
    return [
        Detection(record.scene_id, record.im_id, g.obj_id, tuple(clip_box(g.info.bbox_obj, W, H)), 1.0)
        for g in ground_truth_instances(record, obj_ids)
    ]


@dataclass(frozen=True)
class ImageEstimate:
    """One image's estimate: the distributions of its detections with a valid pose, those without one
    (``Estimator.predict``'s ``None``), and the estimator's seconds (not image loading)."""

    distributions: list[DetectionDistribution]
    invalid: list[Detection]
    seconds: float


def estimate_image(
    estimator: Estimator,
    record: ImageRecord,
    detections: Sequence[Detection],
    *,
    use_depth: bool = True,
    on_batch: Callable[[int, int], None] | None = None,
) -> ImageEstimate:
    """The one way an image is estimated (``predict_split``, ``sceneopt run``'s estimate stage and
    ``Estimator.distributions_for_image`` all call it): its RGB, its depth where the image has one and
    ``use_depth``, then ``Estimator.predict`` batched over its detections (``on_batch(done, total)``
    after each batch)."""
    if not detections:
        return ImageEstimate([], [], 0.0)
    rgb = load_rgb(record)
    depth = load_depth(record) if use_depth and record.depth_path is not None else None
    t0 = time.perf_counter()
    out = estimator.predict(
        rgb, record.camera.K, list(detections), depth, image_path=record.rgb_path, on_batch=on_batch
    )
    seconds = time.perf_counter() - t0
    dists, invalid = [], []
    for det, d in zip(detections, out, strict=True):
        if d is None:
            invalid.append(det)
        else:
            dists.append(DetectionDistribution(record.scene_id, record.im_id, d))
    return ImageEstimate(dists, invalid, seconds)


@dataclass(frozen=True)
class SplitPrediction:
    """Distributions of every detection, their modes as BOP19 estimates, the seconds per image, and the
    detections that gave no valid pose (``Estimator.predict``'s ``None``)."""

    distributions: list[DetectionDistribution]
    estimates: list[PoseEstimate]
    image_seconds: dict[tuple[int, int], float]
    invalid: list[Detection]


def predict_split(
    estimator: Estimator,
    dataset: BopDataset,
    split: str,
    detections: Sequence[Detection] | None,
    *,
    use_depth: bool = False,
    on_image: Callable[[float, int], None] | None = None,
    source: str | Path | None = None,
) -> SplitPrediction:
    """Estimate every image of ``split`` that has detections (``None``: ground-truth boxes).

    Before any work, every image with detections is checked: its intrinsics against its size (the one
    rule of ``eprogdr.geometry.check_intrinsics``), its boxes on it and of the estimator's objects;
    errors name ``source`` (the detections file) and the image.

    The time of an image covers the estimator only (crops, network, PnP, sampling; not image loading),
    BOP's per-image convention. ``on_image(done, total)`` reports progress: ``done`` counts the images
    finished, with the fraction of the current one's detections (it ticks after each batch of
    ``estimator.options.max_batch`` boxes, so an image with many boxes shows progress).
    """
    records = list(dataset.images(split))
    by_image: dict[tuple[int, int], list[Detection]] = {}
    if detections is not None:
        known = {(r.scene_id, r.im_id) for r in records}
        for d in detections:
            if (d.scene_id, d.im_id) not in known:
                raise InputError(
                    f"detection for scene {d.scene_id} im_id {d.im_id}, which split {split!r} does not have",
                    path=source,
                    field="detections",
                )
            by_image.setdefault((d.scene_id, d.im_id), []).append(d)
    work: list[tuple[ImageRecord, list[Detection]]] = []
    for rec in records:
        dets = (
            ground_truth_detections(rec, estimator.obj_ids)
            if detections is None
            else by_image.get((rec.scene_id, rec.im_id), [])
        )
        if dets:
            _check_image_inputs(estimator, rec, dets, source)
        work.append((rec, dets))
    dists: list[DetectionDistribution] = []
    estimates: list[PoseEstimate] = []
    seconds: dict[tuple[int, int], float] = {}
    invalid: list[Detection] = []
    for n, (rec, dets) in enumerate(work):
        if dets:
            got = estimate_image(
                estimator, rec, dets, use_depth=use_depth, on_batch=_within(on_image, n, len(work))
            )
            seconds[(rec.scene_id, rec.im_id)] = got.seconds
            dists += got.distributions
            invalid += got.invalid
            estimates += mode_estimates(got.distributions, got.seconds)
        if on_image is not None:
            on_image(n + 1, len(records))
    return SplitPrediction(dists, estimates, seconds, invalid)


def _within(
    on_image: Callable[[float, int], None] | None, n: int, total_images: int
) -> Callable[[int, int], None] | None:
    """``Estimator.predict``'s per-batch progress of image ``n`` as ``on_image``'s fractional count."""
    if on_image is None:
        return None
    return lambda done, total: on_image(n + done / total, total_images)


def _check_image_inputs(
    estimator: Estimator, rec: ImageRecord, dets: Sequence[Detection], source: str | Path | None
) -> None:
    """An image's intrinsics and detections, checked before any work (see :func:`predict_split`)."""
    W, H = load_image_size(rec)
    where = f"scene {rec.scene_id} im_id {rec.im_id}"
    camera_file = rec.rgb_path.parent.parent / "scene_camera.json" if rec.rgb_path is not None else None
    check_intrinsics(rec.camera.K, (W, H), path=camera_file, field="cam_K", where=where)
    try:
        estimator.check_detections(dets, (W, H))
    except InputError as e:
        image = rec.rgb_path.name if rec.rgb_path is not None else "no image file"
        path = source if source is not None else rec.rgb_path
        raise InputError(f"{where} ({image}): {e.detail}", path=path, field=e.field) from None


def mean_ms_per_roi(pred: SplitPrediction) -> float:
    n = len(pred.distributions) + len(pred.invalid)
    return 1000.0 * float(np.sum(list(pred.image_seconds.values()))) / max(n, 1)
