"""How well a pose distribution knows whether its own mode is right.

The distribution's probability that its mode is right is the weight of its samples within MSSD < 0.1 d of
the mode (:func:`mode_confidence`); the mode *is* right when its MSSD to the ground truth is below 0.1 d
(:func:`mode_correct`). Over many detections the two are compared by the expected calibration error over
equal-width bins (Guo et al., ICML 2017; :func:`expected_calibration_error`) and by the log-loss, a proper
scoring rule, which is what a temperature is fitted to (:func:`log_loss`; ``eprogdr.estimator.calibrate``).

The Laplace covariance is scored as an error model: the squared Mahalanobis distance of the ground
truth (its symmetric member nearest the mode) from the mode in GTSAM's tangent [ω, v]
(:func:`ellipsoid_distance2`), against χ²₆ — of the modes right by ADD(-S) < 0.1 d (:func:`add_s_right`),
the share inside the 90 % ellipsoid should be about 0.9 (:func:`inside_ellipsoid`).

The MSSD between hundreds of samples and a mode uses a coarser set than BOP's scoring
(:func:`confidence_sets`): at most ~300 points of the evaluation model and 36 steps per continuous
symmetry, so that scoring a detection costs milliseconds; the nearest symmetric member of the ground
truth is found among the full set (BOP's 0.01 rad steps), since a 5° step would put a sharp covariance's
truth outside its ellipsoid.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from eprogdr.bop.records import ObjectModel
from eprogdr.bop.symmetry import symmetry_transforms
from eprogdr.errors import InputError
from eprogdr.geometry import invert_pose, se3_log
from eprogdr.metrics.pose_errors import add, adi, mssd

RIGHT_FRACTION = 0.1
"""A mode is right within this fraction of the object's diameter (MSSD), as ADD(-S) 0.1 d counts it."""
ECE_BINS = 10
CONFIDENCE_POINTS = 300
CONFIDENCE_CONTINUOUS_STEPS = 36
LOG_LOSS_EPS = 1e-3
"""Confidences are clipped to [ε, 1 − ε] in the log-loss: one sure, wrong detection costs ln(1/ε) ≈ 6.9,
not infinity (a distribution's sample weights can put exactly 0 or 1 inside the ball)."""


ELLIPSOID_LEVEL = 0.9


@dataclass(frozen=True)
class ConfidenceSet:
    """The geometry of one object's confidence: points (N, 3) metres, symmetries (S, 4, 4) for the MSSD,
    fine_symmetries (F, 4, 4) for the nearest symmetric pose, diameter m."""

    points: np.ndarray
    symmetries: np.ndarray
    fine_symmetries: np.ndarray
    diameter: float


def confidence_sets(
    models: Mapping[int, ObjectModel], eval_models: Mapping[int, ObjectModel] | None = None
) -> dict[int, ConfidenceSet]:
    """Per object: ~300 points of its evaluation model (``eval_models``, default ``models``), its
    symmetries with 36 steps per continuous one (and the full set), and its diameter."""
    eval_models = models if eval_models is None else eval_models
    out = {}
    for o, m in models.items():
        if o not in eval_models:
            raise InputError(f"object {o} has no evaluation model", field="eval_models")
        v = np.asarray(eval_models[o].vertices, dtype=np.float64)
        pts = v[:: max(len(v) // CONFIDENCE_POINTS, 1)]
        coarse = symmetry_transforms(m, n_continuous=CONFIDENCE_CONTINUOUS_STEPS)
        out[o] = ConfidenceSet(pts, coarse, symmetry_transforms(m), float(m.diameter))
    return out


def closest_symmetric(T_ref: np.ndarray, T_gt: np.ndarray, symmetries: np.ndarray) -> np.ndarray:
    """The member ``T_gt · S`` (4, 4) of the ground truth's symmetry class whose rotation is nearest
    ``T_ref``'s (largest trace of R_ref^T R); symmetries (S, 4, 4)."""
    cand = T_gt[None] @ symmetries
    return cand[int(np.argmax(np.einsum("ij,sij->s", T_ref[:3, :3], cand[:, :3, :3])))]


def ellipsoid_distance2(
    mode: np.ndarray, covariance: np.ndarray, T_gt: np.ndarray, geom: ConfidenceSet
) -> float:
    """ξᵀ Σ⁻¹ ξ with ξ = Log(mode⁻¹ T_gt*) in GTSAM's [ω, v] and T_gt* the symmetric member of the ground
    truth nearest the mode; mode, T_gt (4, 4), covariance (6, 6)."""
    xi = se3_log(invert_pose(mode) @ closest_symmetric(mode, T_gt, geom.fine_symmetries))
    return float(xi @ np.linalg.solve(covariance, xi))


def inside_ellipsoid(distance2: np.ndarray, level: float = ELLIPSOID_LEVEL) -> np.ndarray:
    """Whether each squared Mahalanobis distance lies inside the ``level`` ellipsoid (the χ²₆ quantile)."""
    return np.asarray(distance2) <= chi2.ppf(level, 6)


def mode_confidence(
    samples: np.ndarray, log_weights: np.ndarray, mode: np.ndarray, geom: ConfidenceSet
) -> float:
    """The weight of the samples (K, 4, 4) with normalised ``log_weights`` (K,) within MSSD < 0.1 d of
    ``mode`` (4, 4)."""
    near = mssd(samples, mode, geom.points, geom.symmetries) < RIGHT_FRACTION * geom.diameter
    return float(np.clip(np.sum(np.exp(log_weights)[near]), 0.0, 1.0))


def mode_correct(mode: np.ndarray, T_gt: np.ndarray, geom: ConfidenceSet) -> bool:
    """Whether ``mode`` (4, 4) lies within MSSD < 0.1 d of the ground truth ``T_gt`` (4, 4)."""
    return bool(mssd(mode, T_gt, geom.points, geom.symmetries) < RIGHT_FRACTION * geom.diameter)


def distance_ratio(mode: np.ndarray, T_gt: np.ndarray) -> float:
    """The mode's (4, 4) distance from the camera over the ground truth's (below 1: too near; the
    coordinate scale's measure, ``eprogdr.estimator.calibrate.fit_coordinate_scale``)."""
    return float(np.linalg.norm(mode[:3, 3]) / np.linalg.norm(T_gt[:3, 3]))


def add_s_right(mode: np.ndarray, T_gt: np.ndarray, geom: ConfidenceSet) -> bool:
    """Whether ``mode`` (4, 4) is right by ADD(-S) < 0.1 d (ADI for an object with symmetries, ADD
    otherwise), the looser measure the ellipsoid is scored on: a mode a view should agree on."""
    err = adi if len(geom.symmetries) > 1 else add
    return bool(err(mode, T_gt, geom.points) < RIGHT_FRACTION * geom.diameter)


def expected_calibration_error(confidence: np.ndarray, correct: np.ndarray, bins: int = ECE_BINS) -> float:
    """Σ_b n_b / n · |mean confidence − accuracy| over ``bins`` equal-width confidence bins (n,) -> float;
    NaN for no detections."""
    confidence = np.asarray(confidence, dtype=np.float64)
    correct = np.asarray(correct, dtype=np.float64)
    if confidence.size == 0:
        return float("nan")
    idx = np.minimum((confidence * bins).astype(int), bins - 1)
    err = 0.0
    for b in range(bins):
        m = idx == b
        if m.any():
            err += m.mean() * abs(float(np.mean(confidence[m])) - float(np.mean(correct[m])))
    return err


def log_loss(confidence: np.ndarray, correct: np.ndarray, eps: float = LOG_LOSS_EPS) -> float:
    """The mean negative log-likelihood of ``correct`` (n,) under the confidences (n,), clipped to
    [ε, 1 − ε]; NaN for no detections."""
    p = np.clip(np.asarray(confidence, dtype=np.float64), eps, 1.0 - eps)
    y = np.asarray(correct, dtype=bool)
    if p.size == 0:
        return float("nan")
    return float(-np.mean(np.where(y, np.log(p), np.log1p(-p))))
