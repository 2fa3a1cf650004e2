"""BOP19 evaluation of pose estimates on a BOP dataset split: AR (VSD, MSSD, MSPD) and ADD(-S) 0.1d.

The pipeline of ``eval_bop19_pose.py`` (``docs/metrics.md``) in one pass: for each target (image,
object) keep the ``inst_count`` best-scored estimates, compute their errors against every GT of
the object in the image once (with the early-outs of ``eval_calc_errors.py``), then score every
threshold from those errors (:mod:`eprogdr.metrics.ar_score`). VSD is the slow part: it is only
computed for the kept estimates, the test depth is read once per image, each GT rendered once per
image and each kept estimate once.

Errors use ``models_eval`` (``BopDataset.eval_models``). ADD(-S) uses ADI for objects with
symmetries in ``models_info.json`` and ADD for the others. Targets and valid GTs:
:mod:`eprogdr.metrics.targets`.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import Progress
from rich.table import Table

from eprogdr.atomic_io import atomic_write_text
from eprogdr.bop.dataset import TEST_TARGETS_BOP19, BopDataset, load_depth
from eprogdr.bop.records import ImageRecord, ObjectModel, TestTarget
from eprogdr.bop.results import PoseEstimate
from eprogdr.bop.symmetry import symmetry_transforms
from eprogdr.errors import InputError
from eprogdr.geometry import rotation_error
from eprogdr.metrics.ar_score import ScoreRow, ScoreThresholds, TargetErrors, compute_scores
from eprogdr.metrics.matching import top_n_indices
from eprogdr.metrics.pose_errors import add, adi, centres_within_diameter, mspd, mssd
from eprogdr.metrics.targets import image_gt_valid, load_targets
from eprogdr.metrics.vsd import VSD_DELTA, depth_to_distance, sphere_projections_overlap, vsd_from_distances
from eprogdr.render import render_depth

#: Tolerance of the toolkit's check that all estimates of an image carry the same time (seconds).
TIME_TOLERANCE_S = 0.001


@dataclass(frozen=True)
class EvalConfig:
    """Parameters of the evaluation; the defaults are BOP19's (δ = 15 mm; use 0.005 for ITODD-like data)."""

    vsd_delta: float = VSD_DELTA
    thresholds: ScoreThresholds = field(default_factory=ScoreThresholds)
    max_sym_disc_step: float = 0.01
    #: visib_fract threshold used only when targets are derived from the GT (no targets file).
    min_visib_fract: float = 0.1
    targets_filename: str = TEST_TARGETS_BOP19


@dataclass(frozen=True)
class EvaluationScores:
    """Scores of one split: pooled over all targets (``overall``) and per object (sorted by obj_id).

    ``mean_time_per_image``: seconds, the mean over images of the estimates' ``time``; -1 when any
    estimate has time < 0 (as the toolkit). Recalls and ARs are fractions in [0, 1].
    """

    split: str
    overall: ScoreRow
    per_object: tuple[ScoreRow, ...]
    mean_time_per_image: float
    n_estimates: int
    n_estimates_evaluated: int
    thresholds: ScoreThresholds = field(default_factory=ScoreThresholds)

    def row(self, obj_id: int) -> ScoreRow:
        for r in self.per_object:
            if r.obj_id == obj_id:
                return r
        raise KeyError(obj_id)


# ------------------------------------------------------------------------------------ inputs


def _targets(
    dataset: BopDataset, split: str, records: dict[tuple[int, int], ImageRecord], config: EvalConfig
) -> list[TestTarget]:
    return load_targets(
        dataset, split, records,
        targets_filename=config.targets_filename, min_visib_fract=config.min_visib_fract,
    )


def _check_estimates(
    estimates: Sequence[PoseEstimate],
    models: dict[int, ObjectModel],
    records: dict[tuple[int, int], ImageRecord],
    split: str,
    results_path: Path | None,
) -> float:
    """Validate estimates against the dataset; return the mean time per image (-1 if unknown)."""
    times: dict[tuple[int, int], float] = {}
    times_available = True
    for i, est in enumerate(estimates):
        where = f"estimate {i} (scene_id {est.scene_id}, im_id {est.im_id}, obj_id {est.obj_id})"
        if est.obj_id not in models:
            raise InputError(
                f"{where}: obj_id {est.obj_id} is not one of the dataset's models {sorted(models)}",
                path=results_path,
                field="obj_id",
            )
        if (est.scene_id, est.im_id) not in records:
            raise InputError(
                f"{where}: scene_id {est.scene_id} im_id {est.im_id} is not an image of split {split!r}",
                path=results_path,
                field="im_id",
            )
        if est.time < 0:
            times_available = False
        key = (est.scene_id, est.im_id)
        if times_available and key in times and abs(times[key] - est.time) > TIME_TOLERANCE_S:
            raise InputError(
                f"{where}: time {est.time} differs from {times[key]} of another estimate of the same image "
                "(time is per image)",
                path=results_path,
                field="time",
            )
        times.setdefault(key, est.time)
    if not times_available or not times:
        return -1.0
    # sum of t/n, not sum/n: finite times (up to 1.8e308 s) give a finite mean, so valid JSON
    return float(sum(t / len(times) for t in times.values()))


# ------------------------------------------------------------------------------------ errors


@dataclass
class _ImageContext:
    """What one image's targets share: the test depth (read on first use) and the GT renders."""

    record: ImageRecord
    width: int
    height: int | None = None
    dist_test: np.ndarray | None = None
    gt_dist: dict[int, np.ndarray] = field(default_factory=dict)

    def test_distance(self) -> np.ndarray:
        """Distance image (H, W) of the measured depth, read on first use; InputError when its size
        is not the image's (VSD would compare renders of one size with depth of another)."""
        if self.dist_test is None:
            depth = load_depth(self.record)
            if self.height is not None and depth.shape != (self.height, self.width):
                rec = self.record
                raise InputError(
                    f"scene {rec.scene_id} im_id {rec.im_id}: the depth image is {depth.shape[1]}x"
                    f"{depth.shape[0]} px, the image {self.width}x{self.height} px; expected the same size",
                    path=rec.depth_path,
                    field="depth",
                )
            self.dist_test = depth_to_distance(depth, self.record.camera.K)
        return self.dist_test


def _rigid_for_render(T: np.ndarray) -> np.ndarray:
    """The pose with R replaced by its nearest rotation when it is off by more than rounding.

    Results files carry R with few decimals (the reader accepts 1e-4), the renderer wants a rigid
    transform; the change is far below a pixel.
    """
    if rotation_error(T[:3, :3]) <= 1e-7:
        return T
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    out = T.copy()
    out[:3, :3] = R
    return out


def _target_errors(
    target: TestTarget,
    ests: list[PoseEstimate],
    ctx: _ImageContext,
    gt_valid_image: np.ndarray,
    model: ObjectModel,
    syms: np.ndarray,
    config: EvalConfig,
) -> TargetErrors:
    rec = ctx.record
    gt_ids = [i for i, g in enumerate(rec.gt) if g.obj_id == target.obj_id]
    if len(gt_ids) < target.inst_count:
        raise InputError(
            f"target scene_id {target.scene_id} im_id {target.im_id} obj_id {target.obj_id}: inst_count "
            f"{target.inst_count} but the image has {len(gt_ids)} GT instance(s) of that object",
            field="inst_count",
        )
    keep = top_n_indices(np.array([e.score for e in ests], dtype=np.float64), target.inst_count)
    kept = [ests[i] for i in keep]
    T_est = np.array([e.T_cam_obj for e in kept], dtype=np.float64).reshape(-1, 4, 4)
    E, G = len(kept), len(gt_ids)
    n_tau = len(config.thresholds.vsd_taus)
    err_vsd = np.ones((n_tau, E, G))
    err_mssd = np.full((E, G), np.inf)
    err_mspd = np.full((E, G), np.inf)
    err_ad = np.full((E, G), np.inf)
    d = model.diameter
    K = rec.camera.K
    pts = model.vertices
    ad_fn = adi if model.is_symmetric else add
    est_dist: dict[int, np.ndarray] = {}  # each kept estimate is rendered once, for all its GTs
    for j, gi in enumerate(gt_ids if E else []):
        T_gt = rec.gt[gi].T_cam_obj
        near = centres_within_diameter(T_est[:, :3, 3], T_gt[:3, 3], d)
        if np.any(near):
            err_mssd[near, j] = mssd(T_est[near], T_gt, pts, syms) / d
            err_ad[near, j] = ad_fn(T_est[near], T_gt, pts) / d
        err_mspd[:, j] = mspd(T_est, T_gt, K, pts, syms) * (640.0 / ctx.width)
        for e in range(E):
            if not sphere_projections_overlap(0.5 * d, T_est[e, :3, 3], T_gt[:3, 3]):
                continue  # VSD stays 1, as the toolkit's early-out
            dist_test = ctx.test_distance()
            h, w = dist_test.shape
            if gi not in ctx.gt_dist:
                ctx.gt_dist[gi] = depth_to_distance(render_depth(model.mesh, T_gt, K, w, h), K)
            if e not in est_dist:
                depth = render_depth(model.mesh, _rigid_for_render(T_est[e]), K, w, h)
                est_dist[e] = depth_to_distance(depth, K)
            err_vsd[:, e, j] = vsd_from_distances(
                est_dist[e], ctx.gt_dist[gi], dist_test, d,
                delta=config.vsd_delta, taus=config.thresholds.vsd_taus,
            )
    return TargetErrors(
        scene_id=target.scene_id,
        im_id=target.im_id,
        obj_id=target.obj_id,
        inst_count=target.inst_count,
        scores=np.array([e.score for e in kept], dtype=np.float64),
        gt_valid=gt_valid_image[gt_ids],
        vsd=err_vsd,
        mssd=err_mssd,
        mspd=err_mspd,
        ad=err_ad,
    )


def evaluate(
    dataset: BopDataset,
    split: str,
    estimates: Sequence[PoseEstimate],
    *,
    progress: bool = True,
    config: EvalConfig = EvalConfig(),
    results_path: str | Path | None = None,
) -> EvaluationScores:
    """Score ``estimates`` (``T_cam_obj`` in metres) on ``split`` of ``dataset`` with the BOP19 protocol.

    ``results_path`` only names the results file in error messages. Raises InputError for an obj_id
    without a model, an image that is not in the split, inconsistent per-image times, or a dataset
    whose targets do not fit its GT.
    """
    results_path = Path(results_path) if results_path is not None else None
    records = {(r.scene_id, r.im_id): r for r in dataset.images(split)}
    models = dataset.eval_models()
    mean_time = _check_estimates(estimates, models, records, split, results_path)
    targets = _targets(dataset, split, records, config)
    for t in targets:
        if t.obj_id not in models:
            raise InputError(
                f"target scene_id {t.scene_id} im_id {t.im_id}: obj_id {t.obj_id} has no model "
                f"(models: {sorted(models)})",
                field="obj_id",
            )
    if not targets:
        raise InputError(f"split {split!r} has no targets (no GT instance with enough visibility)")

    by_key: dict[tuple[int, int, int], list[PoseEstimate]] = defaultdict(list)
    for est in estimates:
        by_key[(est.scene_id, est.im_id, est.obj_id)].append(est)
    by_image: dict[tuple[int, int], list[TestTarget]] = defaultdict(list)
    for t in targets:
        by_image[(t.scene_id, t.im_id)].append(t)

    syms_cache: dict[int, np.ndarray] = {}
    results: list[TargetErrors] = []
    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task(f"evaluating {split}", total=len(by_image))
        for key, im_targets in by_image.items():
            rec = records[key]
            inst_counts: dict[int, int] = {}
            for t in im_targets:
                if t.obj_id in inst_counts:
                    raise InputError(
                        f"scene_id {t.scene_id} im_id {t.im_id} obj_id {t.obj_id}: duplicate target",
                        field="obj_id",
                    )
                inst_counts[t.obj_id] = t.inst_count
            gt_valid = image_gt_valid(rec, inst_counts)
            width, height = dataset.image_size(rec)
            ctx = _ImageContext(record=rec, width=width, height=height)
            for t in im_targets:
                model = models[t.obj_id]
                if t.obj_id not in syms_cache:
                    syms_cache[t.obj_id] = symmetry_transforms(model, config.max_sym_disc_step)
                results.append(
                    _target_errors(t, by_key.get((*key, t.obj_id), []), ctx, gt_valid, model,
                                   syms_cache[t.obj_id], config)
                )
            bar.advance(task)

    overall, per_object = compute_scores(results, config.thresholds)
    return EvaluationScores(
        split=split,
        overall=overall,
        per_object=per_object,
        mean_time_per_image=mean_time,
        n_estimates=len(estimates),
        n_estimates_evaluated=int(sum(len(r.scores) for r in results)),
        thresholds=config.thresholds,
    )


def ground_truth_estimates(
    dataset: BopDataset, split: str, *, config: EvalConfig = EvalConfig()
) -> list[PoseEstimate]:
    """The GT of ``split`` as estimates (score 1, time -1): for every target, its valid GTs.

    Only the valid GTs (the ``inst_count`` most visible of each target object) are written, so that
    the top-n selection, which keeps ``inst_count`` estimates per target, keeps exactly them and the
    result scores AR = 1. Order: by image, then GT order.
    """
    records = {(r.scene_id, r.im_id): r for r in dataset.images(split)}
    targets = _targets(dataset, split, records, config)
    by_image: dict[tuple[int, int], dict[int, int]] = defaultdict(dict)
    for t in targets:
        by_image[(t.scene_id, t.im_id)][t.obj_id] = t.inst_count
    out = []
    for key, rec in records.items():
        if key not in by_image:
            continue
        valid = image_gt_valid(rec, by_image[key])
        out.extend(
            PoseEstimate(rec.scene_id, rec.im_id, g.obj_id, 1.0, g.T_cam_obj, -1.0)
            for g, v in zip(rec.gt, valid, strict=True)
            if v
        )
    return out


# ------------------------------------------------------------------------------------ output


def _row_json(r: ScoreRow) -> dict[str, Any]:
    return {
        "bop19_average_recall": r.ar,
        "bop19_average_recall_vsd": r.ar_vsd,
        "bop19_average_recall_mssd": r.ar_mssd,
        "bop19_average_recall_mspd": r.ar_mspd,
        "add_s_0.1d": r.add_s_01d,
        "n_targets": r.n_targets,
        "recall_vsd": [list(x) for x in r.recall_vsd],
        "recall_mssd": list(r.recall_mssd),
        "recall_mspd": list(r.recall_mspd),
    }


def scores_to_json(scores: EvaluationScores) -> dict[str, Any]:
    """A JSON-ready dict: the toolkit's ``scores_bop19.json`` keys plus ADD(-S), counts, per-threshold
    recalls (``recall_vsd[τ][θ]``), the thresholds and one entry per object (keys are obj_id strings)."""
    th = scores.thresholds
    return {
        "split": scores.split,
        **_row_json(scores.overall),
        "bop19_average_time_per_image": scores.mean_time_per_image,
        "n_estimates": scores.n_estimates,
        "n_estimates_evaluated": scores.n_estimates_evaluated,
        "thresholds": {
            "vsd_taus": list(th.vsd_taus),
            "vsd": list(th.vsd),
            "mssd": list(th.mssd),
            "mspd_px_at_width_640": list(th.mspd),
            "add_s_fraction_of_diameter": th.ad,
        },
        "per_object": {str(r.obj_id): _row_json(r) for r in scores.per_object},
    }


def write_scores_json(path: str | Path, scores: EvaluationScores) -> None:
    """Write :func:`scores_to_json` to ``path`` atomically."""
    try:
        text = json.dumps(scores_to_json(scores), indent=2, allow_nan=False)
    except ValueError as e:  # a NaN/Infinity would make the file invalid JSON
        raise InputError(f"the scores hold a non-finite number ({e})", path=path) from None
    atomic_write_text(path, text + "\n")


def scores_table(scores: EvaluationScores) -> Table:
    """A rich table: one row per object, then the pooled row (recalls as fractions)."""
    table = Table(title=f"BOP19 scores, split {scores.split!r}")
    for name in ("obj_id", "targets", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "ADD(-S) 0.1d"):
        table.add_column(name, justify="right")

    def cells(r: ScoreRow) -> list[str]:
        return [str(r.n_targets), *(f"{v:.4f}" for v in (r.ar, r.ar_vsd, r.ar_mssd, r.ar_mspd, r.add_s_01d))]

    for i, r in enumerate(scores.per_object):
        table.add_row(str(r.obj_id), *cells(r), end_section=i == len(scores.per_object) - 1)
    table.add_row("all", *cells(scores.overall), style="bold")
    t = scores.mean_time_per_image
    table.caption = f"mean time per image: {t:.3f} s" if t >= 0 else "mean time per image: not available"
    return table
