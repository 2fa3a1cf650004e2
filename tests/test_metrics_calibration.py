"""The mode's confidence and its calibration scores, each against a formula worked by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eprogdr.errors import InputError
from eprogdr.metrics.calibration import (
    CONFIDENCE_POINTS,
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
from eprogdr.synth.objects import demo_object


def _pose(rotvec=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.6)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def geoms():
    models = {o: demo_object(o) for o in (1, 5)}
    return confidence_sets(models)


def test_the_ece_is_the_binned_gap_between_confidence_and_accuracy():
    conf = np.array([0.05, 0.15, 0.95, 0.95, 1.0])
    right = np.array([0, 1, 1, 0, 1])
    # bin 0: 1/5 |0.05 - 0|; bin 1: 1/5 |0.15 - 1|; bin 9 (1.0 falls in the last bin): 3/5 |0.9667 - 2/3|
    want = 0.2 * 0.05 + 0.2 * 0.85 + 0.6 * abs((0.95 + 0.95 + 1.0) / 3 - 2 / 3)
    assert expected_calibration_error(conf, right) == pytest.approx(want)
    assert expected_calibration_error(np.array([0.7] * 10), np.array([1] * 7 + [0] * 3)) == pytest.approx(0.0)
    assert math.isnan(expected_calibration_error(np.array([]), np.array([])))


def test_the_log_loss_is_the_mean_negative_log_likelihood_clipped_at_eps():
    assert log_loss(np.array([0.8, 0.3]), np.array([1, 0])) == pytest.approx(
        -(math.log(0.8) + math.log(0.7)) / 2
    )
    # a sure, wrong confidence costs ln(1 / eps), not infinity
    assert log_loss(np.array([0.0]), np.array([1])) == pytest.approx(-math.log(1e-3))
    assert log_loss(np.array([1.0]), np.array([1])) == pytest.approx(-math.log(1 - 1e-3))
    # a proper scoring rule: over outcomes 70 % right, the constant confidence 0.7 scores best
    y = np.array([1] * 7 + [0] * 3)
    losses = {p: log_loss(np.full(10, p), y) for p in (0.5, 0.6, 0.7, 0.8, 0.9)}
    assert min(losses, key=losses.get) == 0.7


def test_the_confidence_is_the_weight_within_a_tenth_of_the_diameter(geoms):
    g = geoms[1]
    mode = _pose()
    d = g.diameter
    samples = np.stack([mode, _pose(t=(0.05 * d, 0, 0.6)), _pose(t=(0.2 * d, 0, 0.6)), _pose(t=(0, 0, 1.6))])
    logw = np.log(np.array([0.1, 0.2, 0.3, 0.4]))
    assert mode_confidence(samples, logw, mode, g) == pytest.approx(0.3)
    assert mode_correct(mode, _pose(t=(0.05 * d, 0, 0.6)), g)
    assert not mode_correct(mode, _pose(t=(0.2 * d, 0, 0.6)), g)


def test_the_confidence_counts_a_symmetric_pose_as_the_mode(geoms):
    # the bottle's continuous symmetry: a quarter turn about its axis is the same pose
    bottle = demo_object(5)
    axis = np.asarray(bottle.symmetries_continuous[0][0], dtype=float)
    mode = _pose()
    turned = _pose(rotvec=axis * np.pi / 2)
    tipped = _pose(rotvec=np.cross(axis, [1.0, 0.0, 0.0]) / np.linalg.norm(np.cross(axis, [1.0, 0.0, 0.0])))
    samples = np.stack([turned, tipped])
    assert mode_confidence(samples, np.log([0.5, 0.5]), mode, geoms[5]) == pytest.approx(0.5)
    # the drill has none: the same quarter turn is another pose
    assert mode_confidence(samples, np.log([0.5, 0.5]), mode, geoms[1]) == pytest.approx(0.0)


def test_confidence_sets_are_small_and_start_with_the_identity(geoms):
    for g in geoms.values():
        assert len(g.points) <= 2 * CONFIDENCE_POINTS
        np.testing.assert_allclose(g.symmetries[0], np.eye(4))
    assert len(geoms[5].symmetries) >= 36
    with pytest.raises(InputError, match="object 1 has no evaluation model"):
        confidence_sets({1: demo_object(1)}, {5: demo_object(5)})


def test_the_ellipsoid_distance_is_the_mahalanobis_distance_in_the_tangent(geoms):
    # pure rotations and pure translations have the closed-form logarithms [ω, 0] and [0, t]
    # (GTSAM's order: rotation first), so ξᵀ Σ⁻¹ ξ is a sum of squares over the diagonal covariance
    sig = np.array([0.01, 0.02, 0.03, 0.001, 0.002, 0.003])
    cov = np.diag(sig**2)
    mode = _pose((0.3, -0.2, 0.1), (0.05, -0.02, 0.7))
    w = np.array([0.01, -0.02, 0.015])
    rot = mode @ _pose(w, (0, 0, 0))
    assert ellipsoid_distance2(mode, cov, rot, geoms[1]) == pytest.approx(
        np.sum((w / sig[:3]) ** 2), rel=1e-6
    )
    t = np.array([0.002, 0.001, -0.004])
    shifted = mode @ _pose(t=t)
    assert ellipsoid_distance2(mode, cov, shifted, geoms[1]) == pytest.approx(
        np.sum((t / sig[3:]) ** 2), rel=1e-6
    )
    # the truth's symmetric member nearest the mode: the bottle turned about its axis is the mode itself
    turned = mode @ geoms[5].fine_symmetries[100]
    assert not np.allclose(turned[:3, :3], mode[:3, :3], atol=0.1)
    assert ellipsoid_distance2(mode, cov, turned, geoms[5]) < 1.0
    assert ellipsoid_distance2(mode, cov, turned, geoms[1]) > 1e3
    # χ²₆'s 90 % quantile is 10.645
    np.testing.assert_array_equal(inside_ellipsoid(np.array([10.6, 10.7])), [True, False])


def test_add_s_right_is_adi_for_a_symmetric_object_and_add_otherwise(geoms):
    mode = _pose()
    quarter = geoms[5].fine_symmetries[len(geoms[5].fine_symmetries) // 4]
    assert add_s_right(mode, mode @ quarter, geoms[5])  # the bottle turned about its axis: the same
    assert add_s_right(mode, mode @ _pose(t=(0.05 * geoms[1].diameter, 0, 0)), geoms[1])
    assert not add_s_right(mode, mode @ _pose(rotvec=(0, 0, np.pi / 2), t=(0, 0, 0)), geoms[1])


def test_the_distance_ratio_is_the_modes_distance_from_the_camera_over_the_truths():
    # along the truth's ray or off it, only the distances count; the rotations do not
    gt, mode = np.eye(4), np.eye(4)
    gt[:3, 3] = (0.0, 0.0, 0.8)
    mode[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
    mode[:3, 3] = (0.3, 0.0, 0.4)  # 0.5 m from the camera
    assert distance_ratio(mode, gt) == pytest.approx(0.625)
    assert distance_ratio(gt, gt) == 1.0
