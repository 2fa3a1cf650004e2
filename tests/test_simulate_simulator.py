"""The distribution simulator: determinism, presets, error model, density normalisation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eprogdr.errors import InputError
from eprogdr.geometry import bbox_corners, invert_pose, make_pose, se3_log, so3_log
from eprogdr.simulate import (
    SimulatorConfig,
    confusable_transform,
    mixture_log_density,
    simulate_distributions,
)
from sceneopt.frontend.symmetric_distance import symmetric_distance
from tests.sceneopt_fixtures import make_dataset, models


def _gt_lookup(ds):
    out = {}
    for sid, scene in ds.scenes.items():
        for im_id, rec in scene.images.items():
            out[(sid, im_id)] = rec.gt
    return out


def test_same_seed_same_distributions_and_other_seed_differs():
    ds = make_dataset({1: [1, 5, 6]}, n_views=2)
    cfg = SimulatorConfig.preset("ambiguous")
    a = simulate_distributions(ds, "test", cfg, seed=3)
    b = simulate_distributions(ds, "test", cfg, seed=3)
    c = simulate_distributions(ds, "test", cfg, seed=4)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x.scene_id, x.im_id, x.distribution.obj_id) == (y.scene_id, y.im_id, y.distribution.obj_id)
        np.testing.assert_array_equal(x.distribution.samples, y.distribution.samples)
        np.testing.assert_array_equal(x.distribution.log_weights, y.distribution.log_weights)
        np.testing.assert_array_equal(x.distribution.log_density, y.distribution.log_density)
    assert any(
        x.distribution.samples.shape != y.distribution.samples.shape
        or not np.array_equal(x.distribution.samples, y.distribution.samples)
        for x, y in zip(a, c, strict=False)
    )


def test_per_image_streams_do_not_depend_on_which_scenes_are_simulated():
    ds = make_dataset({1: [1, 3], 2: [5, 6]}, n_views=2)
    cfg = SimulatorConfig.preset("realistic")
    both = [d for d in simulate_distributions(ds, "test", cfg, seed=0) if d.scene_id == 2]
    only = simulate_distributions(ds, "test", cfg, seed=0, scene_ids=[2])
    assert len(both) == len(only)
    for x, y in zip(both, only, strict=True):
        np.testing.assert_array_equal(x.distribution.samples, y.distribution.samples)


def test_exact_preset_puts_every_sample_on_the_ground_truth():
    ds = make_dataset({1: [1, 3, 5, 6]}, n_views=3)
    dets = simulate_distributions(ds, "test", SimulatorConfig.preset("exact"), seed=0)
    gt = _gt_lookup(ds)
    assert len(dets) == 4 * 3  # everything visible, nothing missed, no outliers
    for d in dets:
        inst = [g for g in gt[(d.scene_id, d.im_id)] if g.obj_id == d.distribution.obj_id]
        assert len(inst) == 1
        np.testing.assert_allclose(d.distribution.mode, inst[0].T_cam_obj, atol=1e-12)
        np.testing.assert_allclose(
            d.distribution.samples, np.broadcast_to(inst[0].T_cam_obj, (128, 4, 4)), atol=1e-12
        )
        assert abs(np.logaddexp.reduce(d.distribution.log_weights)) < 1e-9


def test_ambiguous_preset_rates_of_wrong_modes_and_outliers():
    # 6 scenes x 4 views x 6 objects = 144 true detections.
    ds = make_dataset({s: [1, 2, 3, 4, 5, 6] for s in range(6)}, n_views=4)
    dets = simulate_distributions(ds, "test", SimulatorConfig.preset("ambiguous"), seed=0)
    gt = _gt_lookup(ds)
    n_true = 144
    wrong_top = outliers = 0
    for d in dets:
        m = models()[d.distribution.obj_id]
        corners = bbox_corners(m.bbox_min, m.bbox_size)
        from eprogdr.bop.symmetry import symmetry_transforms

        syms = symmetry_transforms(m, n_continuous=64)
        cands = [g.T_cam_obj for g in gt[(d.scene_id, d.im_id)] if g.obj_id == d.distribution.obj_id]
        dist = min(float(symmetric_distance(d.distribution.mode, T, corners, syms)[0]) for T in cands)
        # An outlier has a wrong label at a real instance, or a random pose.
        if dist > 0.3 * m.diameter:
            wrong_top += 1
    outliers = len(dets) - n_true
    # Binomial(144, 0.3): 3 sigma = 16; Poisson(0.1 x 144): 3 sigma = 11. Wrong-label outliers at an
    # instance whose label happens to exist near are counted in wrong_top too, hence the wide upper bound.
    assert 0.3 * n_true - 17 <= wrong_top - 0 <= 0.3 * n_true + 17 + outliers
    assert 0.1 * n_true - 12 <= outliers <= 0.1 * n_true + 12


def test_mug_wrong_mode_puts_the_handle_on_the_other_side():
    from eprogdr.bop.symmetry import symmetry_transforms

    mug = models()[6]
    F = confusable_transform(mug, symmetry_transforms(mug))
    w = so3_log(F[:3, :3])
    assert math.degrees(np.linalg.norm(w)) == pytest.approx(180.0, abs=1e-6)
    assert abs(abs(w[2]) / np.linalg.norm(w) - 1.0) < 1e-9  # about the body's (z) axis
    # Bottle: every rotation about z is a symmetry, so its wrong mode is a flip.
    bottle = models()[5]
    Fb = confusable_transform(bottle, symmetry_transforms(bottle))
    axis = so3_log(Fb[:3, :3])
    assert abs(axis[2]) < 1e-9


def test_bottle_samples_spread_along_its_axis():
    ds = make_dataset({1: [5]}, n_views=1)
    d = simulate_distributions(ds, "test", SimulatorConfig(perturb_mode=False), seed=0)[0].distribution
    rel = invert_pose(d.mode) @ d.samples
    yaw = np.arctan2(rel[:, 1, 0], rel[:, 0, 0])
    # 32 copies about the axis: the samples cover the circle, not one spot.
    assert np.ptp(yaw) > math.radians(300)
    assert len(np.unique(np.round(yaw / (2 * math.pi / 32)))) >= 16


def test_log_density_integrates_to_one():
    # ∫ p dHaar(π²) dt by importance sampling: R uniform (density 1/π² w.r.t. Haar of mass π²),
    # t from a Gaussian proposal q; E[p / (q / π²)] = 1.
    rng = np.random.default_rng(0)
    n = 200_000
    mean = make_pose(Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix(), np.array([0.1, 0.0, 0.6]))
    cov = np.diag([0.25**2, 0.3**2, 0.2**2, 0.04**2, 0.05**2, 0.03**2])
    cov[0, 3] = cov[3, 0] = 0.5 * 0.25 * 0.04
    R = Rotation.random(n, random_state=1).as_matrix()
    sig_t = 0.12
    t = mean[:3, 3] + sig_t * rng.standard_normal((n, 3))
    log_q = (
        -0.5 * np.sum(((t - mean[:3, 3]) / sig_t) ** 2, -1)
        - 1.5 * math.log(2 * math.pi)
        - 3 * math.log(sig_t)
    )
    T = make_pose(R, t)
    log_p = mixture_log_density(T, mean[None], cov[None], np.zeros(1))
    integral = float(np.mean(np.exp(log_p - log_q + 2 * math.log(math.pi))))
    assert integral == pytest.approx(1.0, abs=0.06)


def test_log_weights_are_importance_weights_of_the_density():
    ds = make_dataset({1: [1]}, n_views=1)
    d = simulate_distributions(
        ds, "test", SimulatorConfig(perturb_mode=False, spread_continuous=False), seed=0
    )
    dist = d[0].distribution
    assert abs(np.logaddexp.reduce(dist.log_weights)) < 1e-9
    # Samples near the mode have a higher density than those far from it.
    r = np.linalg.norm(se3_log(invert_pose(dist.mode) @ dist.samples)[:, 3:], axis=-1)
    assert np.corrcoef(r, dist.log_density)[0, 1] < -0.3


def test_config_from_yaml_with_preset_and_overrides(tmp_path):
    p = tmp_path / "sim.yaml"
    p.write_text("preset: ambiguous\nnum_samples: 64\nsigma_px: 2.0\n")
    cfg = SimulatorConfig.from_file(p)
    assert cfg.num_samples == 64 and cfg.sigma_px == 2.0 and cfg.wrong_mode_highest_prob == 0.3
    j = tmp_path / "sim.json"
    j.write_text('{"outlier_prob": 0.2, "score_range": [0.5, 0.9]}')
    assert SimulatorConfig.from_file(j).score_range == (0.5, 0.9)


def test_config_errors_name_the_file_and_field(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("num_sample: 64\n")
    with pytest.raises(InputError, match=r"bad\.yaml.*unknown simulator options \['num_sample'\]"):
        SimulatorConfig.from_file(p)
    p.write_text("wrong_mode_prob: 0.1\nwrong_mode_highest_prob: 0.2\n")
    with pytest.raises(InputError, match=r"bad\.yaml: simulator\.wrong_mode_highest_prob: expected at most"):
        SimulatorConfig.from_file(p)
    with pytest.raises(InputError, match="unknown simulator preset 'noisy'"):
        SimulatorConfig.preset("noisy")
    with pytest.raises(InputError, match="simulator.sigma_px"):
        SimulatorConfig(sigma_px=0.0)


def test_laplace_covariance_is_the_inverse_gauss_newton_information_of_the_corner_projections():
    from eprogdr.geometry import se3_exp
    from eprogdr.simulate import laplace_covariance

    rng = np.random.default_rng(4)
    K = np.array([[600.0, 0.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]])
    corners = bbox_corners(np.array([-0.04, -0.03, -0.05]), np.array([0.08, 0.06, 0.1]))
    T = make_pose(se3_exp(np.r_[rng.normal(size=3), 0, 0, 0])[:3, :3], np.array([0.05, -0.02, 0.7]))

    def project(xi):
        p = corners @ (T @ se3_exp(xi))[:3, :3].T + (T @ se3_exp(xi))[:3, 3]
        return (p @ K.T)[:, :2] / p[:, 2:3]

    # Independent truth: central finite differences of the projection, not the analytic chain rule.
    J = np.stack([(project(h) - project(-h)).ravel() / 2e-6 for h in 1e-6 * np.eye(6)], axis=1)
    sigma = 1.5
    expected = np.linalg.inv(J.T @ J / sigma**2)
    got = laplace_covariance(T, K, corners, sigma)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-12)
    # Depth noise adds σ_z² along the ray to the centre, in the object frame's translation part.
    ray = T[:3, 3] / np.linalg.norm(T[:3, 3])
    u = np.r_[np.zeros(3), T[:3, :3].T @ ray]
    with_depth = laplace_covariance(T, K, corners, sigma, 0.01)
    np.testing.assert_allclose(with_depth - got, 1e-4 * np.outer(u, u), atol=1e-9)
