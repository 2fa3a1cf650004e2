"""Running the estimator over a BOP split: ground-truth or file detections in, distributions and BOP19
results (the modes, with per-image inference times) out."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from eprogdr.bop.dataset import BopDataset, load_depth, load_image_size, load_rgb
from eprogdr.bop.detections import Detection
from eprogdr.bop.records import ImageRecord
from eprogdr.bop.results import PoseEstimate
from eprogdr.data.roi_dataset import clip_box
from eprogdr.distribution import DetectionDistribution
from eprogdr.errors import InputError
from eprogdr.estimator.estimator import Estimator

GT_MIN_VISIB_FRACT = 0.1
"""Ground-truth boxes are made for instances at least this visible (BOP19's target definition)."""


def ground_truth_detections(record: ImageRecord, obj_ids: Sequence[int] | None = None) -> list[Detection]:
    """One detection per sufficiently visible GT instance: its amodal box clipped to the image, score 1."""
    W, H = load_image_size(record)
    out = []
    for g in record.gt:
        if g.info is None:
            raise InputError(
                f"scene {record.scene_id} im_id {record.im_id}: ground-truth boxes need scene_gt_info.json",
                field="detections",
            )
        if g.info.visib_fract < GT_MIN_VISIB_FRACT or (obj_ids is not None and g.obj_id not in obj_ids):
            continue
        out.append(
            Detection(record.scene_id, record.im_id, g.obj_id, tuple(clip_box(g.info.bbox_obj, W, H)), 1.0)
        )
    return out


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
    on_image: Callable[[int, int], None] | None = None,
) -> SplitPrediction:
    """Estimate every image of ``split`` that has detections (``None``: ground-truth boxes).

    The time of an image covers the estimator only (crops, network, PnP, sampling; not image loading),
    BOP's per-image convention. ``on_image(done, total)`` reports progress.
    """
    records = list(dataset.images(split))
    by_image: dict[tuple[int, int], list[Detection]] = {}
    if detections is not None:
        known = {(r.scene_id, r.im_id) for r in records}
        for d in detections:
            if (d.scene_id, d.im_id) not in known:
                raise InputError(
                    f"detection for scene {d.scene_id} im_id {d.im_id}, which split {split!r} does not have",
                    field="detections",
                )
            by_image.setdefault((d.scene_id, d.im_id), []).append(d)
    dists: list[DetectionDistribution] = []
    estimates: list[PoseEstimate] = []
    seconds: dict[tuple[int, int], float] = {}
    invalid: list[Detection] = []
    for n, rec in enumerate(records):
        key = (rec.scene_id, rec.im_id)
        dets = (
            ground_truth_detections(rec, estimator.obj_ids) if detections is None else by_image.get(key, [])
        )
        if dets:
            rgb = load_rgb(rec)
            depth = load_depth(rec) if use_depth else None
            t0 = time.perf_counter()
            out = estimator.predict(rgb, rec.camera.K, dets, depth)
            seconds[key] = time.perf_counter() - t0
            for det, d in zip(dets, out, strict=True):
                if d is None:
                    invalid.append(det)
                    continue
                dists.append(DetectionDistribution(rec.scene_id, rec.im_id, d))
                estimates.append(
                    PoseEstimate(rec.scene_id, rec.im_id, d.obj_id, d.score, d.mode, seconds[key])
                )
        if on_image is not None:
            on_image(n + 1, len(records))
    return SplitPrediction(dists, estimates, seconds, invalid)


def mean_ms_per_roi(pred: SplitPrediction) -> float:
    n = len(pred.distributions) + len(pred.invalid)
    return 1000.0 * float(np.sum(list(pred.image_seconds.values()))) / max(n, 1)
