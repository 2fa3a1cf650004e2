"""The detect and estimate stages: 2D boxes per image, then one pose distribution per box.

Both go image by image (each image is read once per stage) and report ``progress(stage, done,
total)``; the seconds per image cover the network only (not image loading), BOP's convention. The detect
stage counts images, the estimate stage detections (an image may hold hundreds of boxes).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from eprogdr.bop.detections import Detection
from eprogdr.bop.records import ObjectModel
from eprogdr.distribution import DetectionDistribution
from sceneopt.inputs.images import ImageSet

if TYPE_CHECKING:
    from eprogdr.estimator import Estimator

Progress = Callable[[str, int, int], None]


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
    detections of each image (depth refinement where the image has depth and ``use_depth``). The
    progress counts detections."""
    from eprogdr.estimator.dataset_predict import estimate_image

    by_image: dict[int, list[Detection]] = {}
    for d in detections:
        by_image.setdefault(d.im_id, []).append(d)
    dists: list[DetectionDistribution] = []
    invalid: list[Detection] = []
    seconds: dict[int, float] = {}
    n_done = 0
    for im_id in images.im_ids:
        dets = by_image.get(im_id, [])
        if dets:
            got = estimate_image(
                estimator,
                images.records[im_id],
                dets,
                use_depth=use_depth,
                on_batch=None if progress is None else _batch_progress(progress, n_done, len(detections)),
            )
            dists += got.distributions
            invalid += got.invalid
            seconds[im_id] = got.seconds
        n_done += len(dets)
        if progress is not None:
            progress("estimate", n_done, len(detections))
    return dists, invalid, seconds


def _batch_progress(progress: Progress, before: int, total: int) -> Callable[[int, int], None]:
    """``Estimator.predict``'s ``on_batch(done, n)`` as the stage's progress in detections, so that an
    image with many boxes moves the bar too."""
    return lambda done, _n: progress("estimate", before + done, total)


def depth_spread(distributions: Sequence[DetectionDistribution]) -> tuple[float, float] | None:
    """(median width of the 90 % interval of the samples' camera depth, median mode depth) in metres,
    over ``distributions`` (weighted quantiles of each one's samples); None when there are none.

    From one RGB image the depth of an object is what its apparent size implies, so the interval is
    wide where the estimator is unsure of the size; with a depth image it is centimetres.
    """
    if not distributions:
        return None
    widths, depths = [], []
    for d in distributions:
        dist = d.distribution
        z = np.asarray(dist.samples, dtype=np.float64)[:, 2, 3]
        w = np.exp(np.asarray(dist.log_weights, dtype=np.float64) - np.max(dist.log_weights))
        order = np.argsort(z)
        cdf = np.cumsum(w[order]) / np.sum(w)
        lo, hi = np.interp([0.05, 0.95], cdf, z[order])
        widths.append(hi - lo)
        depths.append(float(dist.mode[2, 3]))
    return float(np.median(widths)), float(np.median(depths))
