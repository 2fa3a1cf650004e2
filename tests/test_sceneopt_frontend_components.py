"""Compression of pose distributions into mixture components (symmetry-aware clustering)."""

from __future__ import annotations

import numpy as np
import pytest

from eprogdr.distribution import PoseDistribution
from eprogdr.errors import InputError
from eprogdr.geometry import bbox_corners, invert_pose, make_pose, se3_exp, se3_log, so3_exp
from sceneopt.frontend.components import ComponentOptions, compress_distribution, make_detection
from sceneopt.frontend.symmetric_distance import symmetric_distance

CORNERS = bbox_corners(np.array([-0.04, -0.04, -0.08]), np.array([0.08, 0.08, 0.16]))
MODE = make_pose(so3_exp(np.array([0.3, -0.2, 0.5])), np.array([0.05, -0.02, 0.8]))
LAPLACE = np.diag([0.01**2] * 3 + [0.003**2] * 3)


def _z_symmetries(n: int = 64) -> np.ndarray:
    return make_pose(so3_exp(np.outer(np.arange(n) * 2 * np.pi / n, [0.0, 0.0, 1.0])), np.zeros((n, 3)))


def _dist(
    samples: np.ndarray,
    weights: np.ndarray | None = None,
    mode: np.ndarray = MODE,
    laplace: np.ndarray = LAPLACE,
) -> PoseDistribution:
    k = len(samples)
    w = np.full(k, 1.0 / k) if weights is None else weights / weights.sum()
    return PoseDistribution(
        obj_id=1,
        score=0.8,
        bbox=np.array([0, 0, 10, 10.0]),
        mode=mode,
        covariance=laplace,
        samples=samples,
        log_weights=np.log(w),
        log_density=np.zeros(k),
        cost_at_mode=1.0,
    )


def test_spread_along_continuous_symmetry_gives_one_component():
    rng = np.random.default_rng(0)
    theta = rng.uniform(0, 2 * np.pi, 300)
    noise = se3_exp(rng.normal(size=(300, 6)) * np.array([0.01] * 3 + [0.003] * 3))
    samples = MODE @ make_pose(so3_exp(np.outer(theta, [0, 0, 1.0])), np.zeros((300, 3))) @ noise
    sym = _z_symmetries()
    comps, w_out, cov_out = compress_distribution(_dist(samples), sym, CORNERS)
    assert len(comps) == 1
    assert np.isclose(comps[0].weight + w_out, 1.0) and w_out == ComponentOptions().outlier_weight
    d, _ = symmetric_distance(comps[0].T_cam_obj, MODE, CORNERS, sym)
    assert d < 0.005  # the mean is a symmetric copy of the mode (64-step discretisation: ≤ 2.8°)
    # After alignment the spread about the axis is the discretisation residual, not 360°.
    assert np.sqrt(np.linalg.eigvalsh(comps[0].covariance).max()) < np.deg2rad(5.0)
    np.testing.assert_allclose(cov_out, ComponentOptions().outlier_covariance)


def test_without_symmetries_the_same_spread_splits_into_k_max_components():
    rng = np.random.default_rng(0)
    theta = rng.uniform(0, 2 * np.pi, 300)
    samples = MODE @ make_pose(so3_exp(np.outer(theta, [0, 0, 1.0])), np.zeros((300, 3)))
    comps, _, _ = compress_distribution(_dist(samples), np.eye(4)[None], CORNERS, ComponentOptions(k_max=3))
    assert len(comps) == 3


def test_two_modes_give_two_components_with_their_mass_and_floored_covariance():
    rng = np.random.default_rng(1)
    flip = make_pose(so3_exp(np.array([np.pi / 2, 0, 0])), np.zeros(3))
    a = MODE @ se3_exp(rng.normal(size=(200, 6)) * np.array([0.02] * 3 + [0.004] * 3))
    b = MODE @ flip @ se3_exp(rng.normal(size=(100, 6)) * np.array([0.002] * 3 + [0.001] * 3))
    w = np.concatenate([np.full(200, 0.7 / 200), np.full(100, 0.3 / 100)])
    comps, w_out, _ = compress_distribution(_dist(np.concatenate([a, b]), w), np.eye(4)[None], CORNERS)
    assert len(comps) == 2
    np.testing.assert_allclose([c.weight for c in comps], [0.95 * 0.7, 0.95 * 0.3], atol=1e-9)
    assert np.linalg.norm(se3_log(invert_pose(MODE) @ comps[0].T_cam_obj)) < 0.01
    assert np.linalg.norm(se3_log(invert_pose(MODE @ flip) @ comps[1].T_cam_obj)) < 0.01
    # Component 0's spread (2°) exceeds the Laplace floor; component 1's (0.1°) is floored.
    assert np.sqrt(comps[0].covariance[0, 0]) > 0.015
    for c in comps:
        G = np.kron(np.eye(2), c.T_cam_obj[:3, :3].T @ MODE[:3, :3])
        assert np.linalg.eigvalsh(c.covariance - G @ LAPLACE @ G.T).min() > -1e-12
    assert np.sqrt(comps[1].covariance[0, 0]) >= 0.0099


def test_k_max_limits_components_and_weights_renormalise():
    rng = np.random.default_rng(2)
    axes = [np.array([a, 0, 0.0]) for a in (0.0, 1.0, 2.0, -1.0, -2.0)]
    groups = [
        MODE @ make_pose(so3_exp(ax), np.zeros(3)) @ se3_exp(rng.normal(size=(20, 6)) * 0.001) for ax in axes
    ]
    w = np.concatenate([np.full(20, m) for m in (0.4, 0.25, 0.15, 0.12, 0.08)])
    opts = ComponentOptions(k_max=2, outlier_weight=0.1)
    comps, w_out, _ = compress_distribution(_dist(np.concatenate(groups), w), np.eye(4)[None], CORNERS, opts)
    assert len(comps) == 2 and w_out == 0.1
    np.testing.assert_allclose([c.weight for c in comps], [0.9 * 0.4 / 0.65, 0.9 * 0.25 / 0.65])


def test_a_diffuse_distribution_becomes_one_broad_component_not_none():
    # 512 rotations spread over SO(3), nearly equal weights, a narrow Laplace covariance: every 2 cm
    # cluster is far under min_component_mass (an estimator's output for a detection it cannot resolve)
    rng = np.random.default_rng(4)
    samples = MODE @ make_pose(so3_exp(rng.normal(size=(512, 3)) * 2.0), np.zeros((512, 3)))
    opts = ComponentOptions(min_component_mass=0.05)
    dist = _dist(samples, rng.uniform(0.9, 1.1, 512))
    comps, w_out, _ = compress_distribution(dist, np.eye(4)[None], CORNERS, opts)
    assert len(comps) == 1 and np.isclose(comps[0].weight + w_out, 1.0)
    np.testing.assert_allclose(comps[0].T_cam_obj[:3, 3], MODE[:3, 3], atol=1e-9)
    # the rotation spread is the samples' (tens of degrees), far over the 0.6° Laplace floor
    assert np.sqrt(np.linalg.eigvalsh(comps[0].covariance[:3, :3]).min()) > 0.5


def test_make_detection_keeps_label_score_and_source():
    rng = np.random.default_rng(3)
    samples = MODE @ se3_exp(rng.normal(size=(50, 6)) * 0.005)
    dist = _dist(samples)
    det = make_detection(7, 3, dist, np.eye(4)[None], CORNERS)
    assert (det.index, det.view_id, det.obj_id, det.score) == (7, 3, 1, 0.8)
    assert det.distribution is dist and len(det.components) == 1
    assert np.isclose(sum(c.weight for c in det.components) + det.outlier_weight, 1.0)


def test_nan_samples_are_rejected_with_the_field_named():
    samples = np.repeat(MODE[None], 3, axis=0)
    samples[1, 0, 3] = np.nan
    with pytest.raises(InputError, match="samples"):
        _dist(samples)


def test_bad_symmetries_and_corners_are_rejected():
    dist = _dist(np.repeat(MODE[None], 3, axis=0))
    with pytest.raises(InputError, match=r"symmetries: expected shape \(S, 4, 4\)"):
        compress_distribution(dist, np.eye(4), CORNERS)
    bad = np.eye(4)[None].copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="symmetries: must be finite rigid"):
        compress_distribution(dist, bad, CORNERS)
    with pytest.raises(InputError, match="corners"):
        compress_distribution(dist, np.eye(4)[None], CORNERS[:, :2])


def test_bad_options_are_rejected():
    with pytest.raises(InputError, match="k_max"):
        ComponentOptions(k_max=0)
    with pytest.raises(InputError, match="outlier_weight"):
        ComponentOptions(outlier_weight=1.0)


def test_a_detection_without_components_is_refused():
    from sceneopt.problem import SceneDetection

    with pytest.raises(InputError, match=r"components: detection 3 \(view 1\): expected at least one"):
        SceneDetection(3, 1, 1, 0.9, (), 0.05, np.eye(6))
