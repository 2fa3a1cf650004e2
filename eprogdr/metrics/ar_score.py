"""The BOP19 average recall (AR) and ADD(-S) recall from per-target errors (bop_toolkit
``eval_bop19_pose.py``; ``docs/metrics.md``).

Input: for every target (image, object), the errors of its kept (top-n) estimates against every GT
of that object in the image, already normalised (VSD is unit-free, MSSD and ADD(-S) ÷ diameter,
MSPD × 640 / image width), and which of those GTs are valid. Each (image, object) is matched
once per threshold setting (:func:`eprogdr.metrics.matching.greedy_match`, all settings at once);
recall per setting = matched valid GTs / targets, pooled over all instances (micro-average, the
toolkit's ``recall`` key); per-object rows pool over that object's instances.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from eprogdr.errors import InputError
from eprogdr.metrics.matching import greedy_match, matched_gt_mask
from eprogdr.metrics.vsd import VSD_TAUS

#: θ of BOP19 for VSD and MSSD: np.arange(0.05, 0.51, 0.05), the toolkit's exact float values.
BOP19_FRACTION_THRESHOLDS: tuple[float, ...] = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
#: θ of BOP19 for MSPD in pixels (at an image width of 640).
BOP19_MSPD_THRESHOLDS: tuple[float, ...] = tuple(float(x) for x in np.arange(5, 51, 5))


@dataclass(frozen=True)
class ScoreThresholds:
    """Misalignment tolerances τ (VSD) and correctness thresholds θ; BOP19 defaults."""

    vsd_taus: tuple[float, ...] = VSD_TAUS
    vsd: tuple[float, ...] = BOP19_FRACTION_THRESHOLDS
    mssd: tuple[float, ...] = BOP19_FRACTION_THRESHOLDS
    mspd: tuple[float, ...] = BOP19_MSPD_THRESHOLDS
    #: ADD(-S) threshold as a fraction of the diameter.
    ad: float = 0.1


@dataclass(frozen=True, eq=False)
class TargetErrors:
    """Normalised errors of one target's kept estimates (E) against the GTs (G) of its object.

    scores: (E,); gt_valid: (G,) bool; vsd: (n_tau, E, G); mssd, mspd, ad: (E, G). inf = too far.
    """

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int
    scores: np.ndarray
    gt_valid: np.ndarray
    vsd: np.ndarray
    mssd: np.ndarray
    mspd: np.ndarray
    ad: np.ndarray


@dataclass(frozen=True)
class ScoreRow:
    """Scores of one object (``obj_id``) or of the whole split pooled (``obj_id`` None).

    Recalls are in [0, 1]: ``recall_vsd[i][j]`` at τ_i, θ_j; ``add_s_01d`` is the ADD(-S) recall at
    0.1 x diameter (ADI for symmetric objects, ADD otherwise).
    """

    obj_id: int | None
    n_targets: int
    ar: float
    ar_vsd: float
    ar_mssd: float
    ar_mspd: float
    add_s_01d: float
    recall_vsd: tuple[tuple[float, ...], ...] = field(repr=False)
    recall_mssd: tuple[float, ...] = field(repr=False)
    recall_mspd: tuple[float, ...] = field(repr=False)


@dataclass
class _Counts:
    n_targets: int
    tp_vsd: np.ndarray  # (n_tau, n_theta)
    tp_mssd: np.ndarray
    tp_mspd: np.ndarray
    tp_ad: int = 0


def _recall(tp: np.ndarray | int, n: int) -> np.ndarray:
    # The toolkit's calc_recall: 0 when there is nothing to find.
    return np.asarray(tp, dtype=np.float64) / n if n > 0 else np.zeros(np.shape(tp))


def _row(obj_id: int | None, c: _Counts) -> ScoreRow:
    r_vsd = _recall(c.tp_vsd, c.n_targets)
    r_mssd = _recall(c.tp_mssd, c.n_targets)
    r_mspd = _recall(c.tp_mspd, c.n_targets)
    ar_vsd, ar_mssd, ar_mspd = float(r_vsd.mean()), float(r_mssd.mean()), float(r_mspd.mean())
    return ScoreRow(
        obj_id=obj_id,
        n_targets=c.n_targets,
        ar=float(np.mean([ar_vsd, ar_mssd, ar_mspd])),
        ar_vsd=ar_vsd,
        ar_mssd=ar_mssd,
        ar_mspd=ar_mspd,
        add_s_01d=float(_recall(c.tp_ad, c.n_targets)),
        recall_vsd=tuple(tuple(float(x) for x in row) for row in r_vsd),
        recall_mssd=tuple(float(x) for x in r_mssd),
        recall_mspd=tuple(float(x) for x in r_mspd),
    )


def _true_positives(errors: np.ndarray, t: TargetErrors, thresholds: np.ndarray) -> np.ndarray:
    """errors: (M, E, G), thresholds (M,) -> (M,) matched valid GTs."""
    match = greedy_match(errors, t.scores, thresholds, t.gt_valid)
    return (matched_gt_mask(match, len(t.gt_valid)) & t.gt_valid[None]).sum(axis=1)


def compute_scores(
    targets: Sequence[TargetErrors], thresholds: ScoreThresholds = ScoreThresholds()
) -> tuple[ScoreRow, tuple[ScoreRow, ...]]:
    """AR, AR_VSD, AR_MSSD, AR_MSPD and ADD(-S) recall, pooled and per object (sorted by obj_id).

    The number of targets is the sum of ``inst_count``; each target's ``gt_valid`` must hold exactly
    that many valid GTs of its object.
    """
    n_tau, n_vsd = len(thresholds.vsd_taus), len(thresholds.vsd)
    th_vsd = np.tile(np.asarray(thresholds.vsd, dtype=np.float64), n_tau)  # (n_tau * n_vsd,)
    th_mssd = np.asarray(thresholds.mssd, dtype=np.float64)
    th_mspd = np.asarray(thresholds.mspd, dtype=np.float64)

    def zero() -> _Counts:
        return _Counts(0, np.zeros((n_tau, n_vsd), np.int64), np.zeros(len(th_mssd), np.int64),
                       np.zeros(len(th_mspd), np.int64))

    total = zero()
    per_obj: dict[int, _Counts] = {}
    for t in targets:
        E, G = t.mssd.shape
        if t.vsd.shape != (n_tau, E, G) or t.mspd.shape != (E, G) or t.ad.shape != (E, G):
            raise InputError(
                f"target scene {t.scene_id} im {t.im_id} obj {t.obj_id}: error shapes vsd {t.vsd.shape}, "
                f"mssd {t.mssd.shape}, mspd {t.mspd.shape}, ad {t.ad.shape} do not agree (n_tau {n_tau})",
                field="targets",
            )
        if int(np.count_nonzero(t.gt_valid)) != t.inst_count:
            raise InputError(
                f"target scene {t.scene_id} im {t.im_id} obj {t.obj_id}: {np.count_nonzero(t.gt_valid)} "
                f"valid GTs, expected inst_count = {t.inst_count}",
                field="gt_valid",
            )
        # VSD: one matching per (τ, θ); setting m = i_tau * n_vsd + i_theta.
        vsd_err = np.repeat(t.vsd, n_vsd, axis=0)
        tp_vsd = _true_positives(vsd_err, t, th_vsd).reshape(n_tau, n_vsd)
        tp_mssd = _true_positives(np.broadcast_to(t.mssd, (len(th_mssd), E, G)), t, th_mssd)
        tp_mspd = _true_positives(np.broadcast_to(t.mspd, (len(th_mspd), E, G)), t, th_mspd)
        tp_ad = int(_true_positives(t.ad[None], t, np.array([thresholds.ad]))[0])
        for c in (total, per_obj.setdefault(t.obj_id, zero())):
            c.n_targets += t.inst_count
            c.tp_vsd += tp_vsd
            c.tp_mssd += tp_mssd
            c.tp_mspd += tp_mspd
            c.tp_ad += tp_ad
    return _row(None, total), tuple(_row(o, per_obj[o]) for o in sorted(per_obj))
