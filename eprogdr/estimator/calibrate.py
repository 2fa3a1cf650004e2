"""Fit an estimator checkpoint's coordinate scale and temperatures on validation scenes and write them into
a copy of it.

First the coordinate scale (``fit_coordinate_scale``): the estimator predicts every ground-truth box of
the validation images from RGB alone, with the coordinates as the network predicts them, and the scale
is the inverse of the median ratio of the mode's distance from the camera to the truth's. Scaling the
coordinates about their box's centre scales the pose's translation by the same factor when the box is
centred on the model origin (``eprogdr.estimator.temperature``), so one pass fits it; the median, since
a few modes far off along their rays would pull a mean. RGB alone, because there the coordinates alone
fix the distance; with depth the measurement does. The temperatures are then fitted at that scale. A
scale outside [0.5, 2] is not applied (the command says so and keeps the checkpoint's): coordinates
that far off, a network early in its training, need more training, not a scale.

For each temperature of a grid the estimator predicts every ground-truth box of the validation images
(RGB only, and again with the depth images, there for each pair of a temperature and a scale of the depth
measurement's σ from a second grid, by default 1 alone), and each distribution's probability that its
mode is right is scored against whether it is (``eprogdr.metrics.calibration``). The temperature (RGB-D:
the pair) of least log-loss — a proper scoring rule, so the fit rewards confidences that equal the
frequencies, not merely sharp or broad ones — is the checkpoint's for that input
(``eprogdr.estimator.temperature.Calibration``), among the temperatures whose Laplace covariance stays an
honest error model: between ``ELLIPSOID_FLOOR`` and ``ELLIPSOID_CEILING`` of the ground truths of the
right modes — right by the confidence's own measure, MSSD < 0.1 d — inside the 90 % ellipsoid (fewer:
too sharp, the covariance misses right modes; more: too broad, it would hold them at a far higher
level). Where no temperature of the grid is inside that range, the one nearest it is taken. The
expected calibration error, and the ellipsoid's share over the modes right by ADD(-S) < 0.1 d, are
printed beside them; a best value at one of the grid's ends is reported, since the optimum may lie
beyond it.

The floor once counted the ADD(-S)-right modes, for the multi-view layer's sake: its per-view agreement
test measures each view against its own covariance, and on one tuning split the sharper RGB-D
distributions that the MSSD floor allows fused worse. Measured again on two tuning splits with the
flip-tested detector's boxes, they lose on one split and gain on the other, 0.015 AR in all over four
fused cells, within what a small change of the inputs moves them (``docs/model_card_estimator.md``), so
the distribution is fitted for what it says on its own: its confidence, and the right modes by that
confidence's measure.

Why RGB-D may take two numbers: the temperature weighs the image term, the depth σ scale the depth
term, and they act on different errors — the depth fixes the translation along the ray, the image the
rotation, and the mode's confidence (MSSD < 0.1 d) is lost to either. The refinement's σ is the spread of
its pixels' residuals floored at 5 mm, a guess at a sensor's noise; a grid of scales fits it to the depth
images at hand. For the demo model on its rendered depth the fit takes 0.7, which improves the confidence
a little and costs the fusion with unknown cameras on one held-out split, so the default grid is 1 alone
(``docs/model_card_estimator.md``).

The grid is scored by running the estimator, not by reweighting one set of samples: AMIS draws its
proposal from the tempered distribution, so samples drawn at one temperature say little about the
weight another one puts near the mode. Validation scenes must be scenes that training did not use
(the recipe holds out the last ``val_scenes`` of its split); the held-out test scenes stay for scoring.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eprogdr.bop.dataset import BopDataset, load_depth, load_rgb
from eprogdr.checkpoints import ESTIMATOR
from eprogdr.checkpoints.io import checkpoint_kind, load_checkpoint, save_checkpoint
from eprogdr.errors import InputError
from eprogdr.estimator.dataset_predict import (
    GT_MIN_VISIB_FRACT,
    ground_truth_detections,
    ground_truth_instances,
)
from eprogdr.estimator.temperature import (
    MAX_COORDINATE_SCALE,
    MIN_COORDINATE_SCALE,
    Calibration,
    check_depth_sigma_scale,
    check_temperature,
)
from eprogdr.metrics.calibration import (
    add_s_right,
    confidence_sets,
    distance_ratio,
    ellipsoid_distance2,
    expected_calibration_error,
    inside_ellipsoid,
    log_loss,
    mode_confidence,
    mode_correct,
)

DEFAULT_TEMPERATURES = (0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.6, 0.8, 1.0)
DEFAULT_DEPTH_SIGMA_SCALES = (1.0,)
ELLIPSOID_FLOOR = 0.75
"""The least share of right modes whose ground truth lies inside the 90 % ellipsoid (the lower bound of the
project's calibration target, 0.75-0.98)."""
ELLIPSOID_CEILING = 0.98
"""The largest such share (the target's upper bound)."""
CALIBRATION_KEY = "calibration"
"""The checkpoint's field that holds the temperatures (``eprogdr.checkpoints.contents``)."""


@dataclass(frozen=True)
class TemperatureScore:
    """How the distributions at one temperature (and, RGB-D, depth σ scale) score on the validation
    detections."""

    temperature: float
    n: int
    log_loss: float
    ece: float
    mean_confidence: float
    accuracy: float
    ellipsoid_90: float
    """The share of modes right by ADD(-S) < 0.1 d whose ground truth is inside the 90 % ellipsoid (NaN:
    no such mode). Printed beside the floor, not used by it: ADD(-S) also counts modes that are close on
    average but wrong under the object's declared symmetries."""
    depth_sigma_scale: float = 1.0
    """The factor on the depth measurement's σ (``Calibration.depth_sigma_scale``; 1 without depth)."""
    ellipsoid_90_mssd: float = float("nan")
    """The same share over the modes right by MSSD < 0.1 d, the confidence's "right" (NaN: none): the
    floor's."""

    @property
    def outside(self) -> float:
        """How far the 90 % ellipsoid's share of the MSSD-right modes' truths lies outside
        [``ELLIPSOID_FLOOR``, ``ELLIPSOID_CEILING``] (0 inside it, or when no mode is right)."""
        share = self.ellipsoid_90_mssd
        if np.isnan(share):
            return 0.0
        return max(ELLIPSOID_FLOOR - share, share - ELLIPSOID_CEILING, 0.0)

    @property
    def honest(self) -> bool:
        """The covariance holds between ``ELLIPSOID_FLOOR`` and ``ELLIPSOID_CEILING`` of the MSSD-right
        modes' truths (or none is right)."""
        return self.outside == 0.0


@dataclass(frozen=True)
class TemperatureFit:
    """The scores of a temperature grid for RGB-only (``with_depth`` False) or RGB-D inference (a grid of
    temperatures × depth σ scales)."""

    with_depth: bool
    scores: tuple[TemperatureScore, ...]

    @property
    def best(self) -> TemperatureScore:
        """The temperature of least log-loss among the honest ones (``TemperatureScore.honest``); none
        honest: the one whose ellipsoid's share lies nearest the range (then the least log-loss)."""
        honest = [s for s in self.scores if s.honest]
        if not honest:
            return min(self.scores, key=lambda s: (s.outside, s.log_loss))
        return min(honest, key=lambda s: s.log_loss)

    @property
    def at_edge(self) -> bool:
        """The best temperature (or depth σ scale) is the grid's smallest or largest: the optimum may lie
        beyond it."""
        best = self.best
        for value in (lambda s: s.temperature, lambda s: s.depth_sigma_scale):
            grid = {value(s) for s in self.scores}
            if len(grid) > 1 and value(best) in (min(grid), max(grid)):
                return True
        return False


def _check_grid(values: Sequence[float], check, what: str, field: str) -> tuple[float, ...]:
    grid = tuple(sorted(check(v, field) for v in values))
    if not grid:
        raise InputError(f"expected at least one {what}", field=field)
    if len(set(grid)) != len(grid):
        raise InputError(f"expected distinct {what}s, got {list(values)}", field=field)
    return grid


def check_temperatures(temperatures: Sequence[float], field: str = "temperatures") -> tuple[float, ...]:
    """A grid of distinct temperatures in [0.001, 1000], sorted; InputError naming ``field``."""
    return _check_grid(temperatures, check_temperature, "temperature", field)


def check_depth_sigma_scales(scales: Sequence[float], field: str = "depth_sigma_scales") -> tuple[float, ...]:
    """A grid of distinct depth σ scales in [0.01, 100], sorted; InputError naming ``field``."""
    return _check_grid(scales, check_depth_sigma_scale, "depth sigma scale", field)


def check_scenes(dataset: BopDataset, split: str, scene_ids: Sequence[int], field: str = "scenes") -> None:
    """Refuse (InputError naming ``field``) no scenes, or scenes that ``split`` does not have."""
    known = dataset.scene_ids(split)
    if not scene_ids or any(s not in known for s in scene_ids):
        raise InputError(f"expected scenes of split {split!r} ({known}), got {list(scene_ids)}", field=field)


def checkpoint_validation_scenes(
    path: str | Path, dataset: BopDataset, split: str | None = None
) -> tuple[str, list[int]]:
    """The split (its config's ``split`` unless ``split`` is given) and the scenes the checkpoint's training
    validated on: the last ``val_scenes`` of that split in ``dataset``. InputError naming ``--scenes`` for a
    checkpoint whose config does not say."""
    from eprogdr.train.holdout import held_out_scenes

    config = load_checkpoint(path).get("config")
    config = config if isinstance(config, dict) else {}
    split = config.get("split") if split is None else split
    n = config.get("val_scenes")
    if not isinstance(split, str) or isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InputError(
            "the checkpoint's config names no validation scenes (split, val_scenes): give the scenes",
            path=path,
            field="--scenes",
        )
    return split, held_out_scenes(dataset, split, n)[1]


def _ground_truth_boxes(estimator, dataset: BopDataset, split: str, scene_ids: Sequence[int], on_image):
    """(record, ground-truth detections, their instances in order) of every image of the scenes that has
    a box of the estimator's objects; ``on_image(done, total)`` after each image, boxes or none."""
    records = [r for s in scene_ids for r in dataset.scene(split, s).images.values()]
    for k, rec in enumerate(records):
        dets = ground_truth_detections(rec, estimator.obj_ids)
        if dets:
            yield rec, dets, ground_truth_instances(rec, estimator.obj_ids)
        if on_image is not None:
            on_image(k + 1, len(records))


@dataclass(frozen=True)
class CoordinateScaleFit:
    """The coordinate scale fitted on the validation detections. n: the RGB-only modes it is fitted on;
    median_ratio: their median distance from the camera over the truth's, with the coordinates as
    predicted."""

    n: int
    median_ratio: float

    @property
    def scale(self) -> float:
        """The inverse of the median ratio (``Calibration.coordinate_scale`` when :attr:`in_range`)."""
        return 1.0 / self.median_ratio

    @property
    def in_range(self) -> bool:
        """The scale lies in [0.5, 2]; beyond, the coordinates are too far off for a scale to mend (they
        need training), and ``eprogdr calibrate`` keeps the checkpoint's."""
        return MIN_COORDINATE_SCALE <= self.scale <= MAX_COORDINATE_SCALE


def fit_coordinate_scale(
    estimator,
    dataset: BopDataset,
    split: str,
    scene_ids: Sequence[int],
    *,
    on_image: Callable[[int, int], None] | None = None,
) -> CoordinateScaleFit:
    """Fit ``Calibration.coordinate_scale`` on the ground-truth boxes of the scenes ``scene_ids`` of
    ``split`` (module docstring): RGB only, on a copy of ``estimator`` whose coordinates are taken as
    predicted (``options.coordinate_scale`` 1). InputError where no detection gives a valid pose."""
    check_scenes(dataset, split, scene_ids)
    est = copy.copy(estimator)
    est.options = dataclasses.replace(estimator.options, coordinate_scale=1.0)
    ratios: list[float] = []
    for rec, dets, gts in _ground_truth_boxes(estimator, dataset, split, scene_ids, on_image):
        dists = est.predict(load_rgb(rec), rec.camera.K, dets, image_path=rec.rgb_path)
        pairs = zip(dists, gts, strict=True)
        ratios += [distance_ratio(d.mode, g.T_cam_obj) for d, g in pairs if d is not None]
    if not ratios:
        raise InputError(
            f"the scenes {list(scene_ids)} of split {split!r} gave no detection to fit the coordinate scale "
            f"on (a ground truth of the checkpoint's objects with visib_fract >= {GT_MIN_VISIB_FRACT} whose "
            "correspondences give a valid pose)",
            path=dataset.split_dir(split),
        )
    return CoordinateScaleFit(len(ratios), float(np.median(ratios)))


def score_temperatures(
    estimator,
    dataset: BopDataset,
    split: str,
    scene_ids: Sequence[int],
    temperatures: Sequence[float] = DEFAULT_TEMPERATURES,
    *,
    with_depth: bool = False,
    depth_sigma_scales: Sequence[float] = DEFAULT_DEPTH_SIGMA_SCALES,
    on_image: Callable[[int, int], None] | None = None,
) -> TemperatureFit:
    """Score each temperature on the ground-truth boxes of the scenes ``scene_ids`` of ``split``.

    estimator: an ``eprogdr.estimator.Estimator`` (not changed: each grid point runs on a copy whose
    ``options.temperature`` and ``options.depth_sigma_scale`` are set). with_depth: predict with each
    image's depth (every image must have one), at every pair of a temperature and one of
    ``depth_sigma_scales`` (not used without depth). Detections whose correspondences give no valid pose
    have no mode and are left out. on_image(done, total): progress after each image.
    """
    temperatures = check_temperatures(temperatures)
    scales = check_depth_sigma_scales(depth_sigma_scales) if with_depth else (1.0,)
    check_scenes(dataset, split, scene_ids)
    geoms = confidence_sets(dataset.models(), dataset.eval_models())
    grid = [(t, s) for t in temperatures for s in scales]
    ests = []
    for t, s in grid:
        est = copy.copy(estimator)
        est.options = dataclasses.replace(estimator.options, temperature=t, depth_sigma_scale=s)
        ests.append(est)
    confidence: list[list[float]] = [[] for _ in grid]
    correct: list[list[bool]] = [[] for _ in grid]
    distance2: list[list[float]] = [[] for _ in grid]
    add_right: list[list[bool]] = [[] for _ in grid]
    for rec, dets, gts in _ground_truth_boxes(estimator, dataset, split, scene_ids, on_image):
        image = load_rgb(rec)
        depth = None
        if with_depth:
            if rec.depth_path is None:
                raise InputError(
                    f"scene {rec.scene_id} im_id {rec.im_id} has no depth image: RGB-D calibration needs "
                    "one for every validation image",
                    path=dataset.scene_dir(split, rec.scene_id),
                    field="depth",
                )
            depth = load_depth(rec)
        for i, est in enumerate(ests):
            dists = est.predict(image, rec.camera.K, dets, depth, image_path=rec.rgb_path)
            for dist, g in zip(dists, gts, strict=True):
                if dist is None:
                    continue
                geom = geoms[g.obj_id]
                confidence[i].append(mode_confidence(dist.samples, dist.log_weights, dist.mode, geom))
                correct[i].append(mode_correct(dist.mode, g.T_cam_obj, geom))
                distance2[i].append(ellipsoid_distance2(dist.mode, dist.covariance, g.T_cam_obj, geom))
                add_right[i].append(add_s_right(dist.mode, g.T_cam_obj, geom))
    scores = []
    for (t, scale), conf, right, d2, near in zip(
        grid, confidence, correct, distance2, add_right, strict=True
    ):
        c, y, d2, near = (
            np.asarray(conf),
            np.asarray(right, dtype=bool),
            np.asarray(d2),
            np.asarray(near, dtype=bool),
        )
        if not len(c):
            raise InputError(
                f"the scenes {list(scene_ids)} of split {split!r} gave no detection to calibrate on (a "
                f"ground truth of the checkpoint's objects with visib_fract >= {GT_MIN_VISIB_FRACT} whose "
                "correspondences give a valid pose)",
                path=dataset.split_dir(split),
            )
        inside = float(np.mean(inside_ellipsoid(d2[near]))) if near.any() else float("nan")
        inside_mssd = float(np.mean(inside_ellipsoid(d2[y]))) if y.any() else float("nan")
        scores.append(
            TemperatureScore(
                t,
                len(c),
                log_loss(c, y),
                expected_calibration_error(c, y),
                float(c.mean()),
                float(y.mean()),
                inside,
                scale,
                inside_mssd,
            )
        )
    return TemperatureFit(with_depth, tuple(scores))


def write_calibrated(src: str | Path, dst: str | Path, calibration: Calibration) -> None:
    """A copy of the estimator checkpoint ``src`` (training or exported) at ``dst``, every field kept and
    ``calibration`` set (atomic, checksummed); InputError for a detector checkpoint."""
    ckpt = load_checkpoint(src)
    kind = checkpoint_kind(ckpt, src)
    if kind != ESTIMATOR:
        raise InputError(
            f"is a {kind} checkpoint: only an estimator's distributions are calibrated", path=src
        )
    save_checkpoint(dst, {**ckpt, CALIBRATION_KEY: dataclasses.asdict(calibration)})
