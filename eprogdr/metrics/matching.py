"""BOP19 selection and matching of estimates to ground truth (bop_toolkit ``eval_calc_scores.py``;
``docs/metrics.md``).

Follows ``eval_calc_errors.py`` (top-n estimates per target), ``eval_calc_scores.py`` (valid GTs:
the ``inst_count`` most visible GTs of each target object, with ``visib_gt_min = -1``) and
``pose_matching.match_poses`` (greedy matching by decreasing score, strict thresholds). The
greedy loop runs over the few estimates of one (image, object) and is vectorized over all
threshold settings at once, so the errors of every (estimate, GT) pair are computed once and
reused for every threshold.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from eprogdr.errors import InputError


def top_n_indices(scores: np.ndarray, n: int) -> np.ndarray:
    """Indices of the ``n`` highest scores, best first; ties keep their input order.

    This is Python's stable ``sorted(..., reverse=True)`` used by the toolkit. scores: (E,) -> (min(n, E),).
    """
    scores = np.asarray(scores, dtype=np.float64)
    order = np.argsort(-scores, kind="stable")
    return order[: max(0, n)]


def valid_gt_mask(
    gt_obj_ids: Sequence[int], visib_fracts: Sequence[float], inst_counts: Mapping[int, int]
) -> np.ndarray:
    """Valid GTs of one image: per target object, its ``inst_count`` GTs with the highest visib_fract.

    gt_obj_ids, visib_fracts: (G,) over the image's GT list; inst_counts: obj_id -> inst_count of the
    image's targets (objects without a target get no valid GT). Ties in visib_fract keep GT order.
    Returns (G,) bool.
    """
    visib = np.asarray(visib_fracts, dtype=np.float64)
    to_add = dict(inst_counts)
    valid = np.zeros(len(gt_obj_ids), dtype=bool)
    for gt_id in np.argsort(-visib, kind="stable"):
        obj_id = int(gt_obj_ids[gt_id])
        if to_add.get(obj_id, 0) > 0:
            valid[gt_id] = True
            to_add[obj_id] -= 1
    return valid


def greedy_match(
    errors: np.ndarray, scores: np.ndarray, thresholds: np.ndarray, gt_valid: np.ndarray
) -> np.ndarray:
    """Greedy matching of one (image, object), for M threshold settings at once.

    errors: (M, E, G) error of estimate e w.r.t. GT g under setting m (already normalised; inf allowed);
    scores: (E,); thresholds: (M,); gt_valid: (G,) bool.
    Estimates are visited by decreasing score (stable); each is matched to the still-unmatched valid GT
    with the smallest error strictly below the threshold (the first such GT on ties).
    Returns (M, E) int: the matched GT index of each estimate, -1 if none.
    """
    errors = np.asarray(errors, dtype=np.float64)
    thresholds = np.asarray(thresholds, dtype=np.float64)
    gt_valid = np.asarray(gt_valid, dtype=bool)
    M, E, G = errors.shape
    if thresholds.shape != (M,) or gt_valid.shape != (G,) or np.shape(scores) != (E,):
        raise InputError(
            f"errors {errors.shape}, thresholds {thresholds.shape}, "
            f"gt_valid {gt_valid.shape}, scores {np.shape(scores)} do not agree",
            field="errors",
        )
    match = np.full((M, E), -1, dtype=np.int64)
    if E == 0 or G == 0:
        return match
    free = np.broadcast_to(gt_valid, (M, G)).copy()  # valid and not matched yet
    rows = np.arange(M)
    for e in top_n_indices(scores, E):
        err = errors[:, e, :]  # (M, G)
        cand = free & (err < thresholds[:, None])
        masked = np.where(cand, err, np.inf)
        best = np.argmin(masked, axis=1)  # first minimum, as the toolkit's strict "<" update
        hit = cand[rows, best]
        match[hit, e] = best[hit]
        free[rows[hit], best[hit]] = False
    return match


def matched_gt_mask(match: np.ndarray, n_gt: int) -> np.ndarray:
    """(M, E) matches from :func:`greedy_match` -> (M, G) bool: which GTs were matched."""
    out = np.zeros((match.shape[0], n_gt), dtype=bool)
    m, e = np.nonzero(match >= 0)
    out[m, match[m, e]] = True
    return out
