"""pose_distribution: normalisation over SE(3), the Haar measure, consistency of samples/covariance,
file round trip, HDR levels and calibration, the train/test weight correction, and degenerate input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import integrate

from eprogdr.distribution import DetectionDistribution, load_distributions, save_distributions
from eprogdr.errors import InputError
from eprogdr.geometry import invert_pose, se3_log, so3_exp
from eprogdr.pnp.distribution import (
    LOG_HAAR_MASS,
    DepthPrior,
    DepthRange,
    DistributionOptions,
    box_depth_range,
    hdr_level,
    hdr_levels,
    log_density_at,
    pose_distribution,
    posterior_mode,
    sample_posterior,
)
from eprogdr.pnp.pose_vector import yvec_to_matrix
from tests.pnp_fixtures import make_problem

F64 = torch.float64


def _haar_density_in_exp_coords(theta: np.ndarray) -> np.ndarray:
    """dμ/d³ω for the Haar measure of total mass π² in exponential coordinates."""
    theta = np.maximum(theta, 1e-12)
    return (1 - np.cos(theta)) / (4 * theta**2)


def test_haar_measure_has_total_mass_pi_squared():
    mass, _ = integrate.quad(lambda th: _haar_density_in_exp_coords(th) * 4 * math.pi * th**2, 0, math.pi)
    assert mass == pytest.approx(math.pi**2, rel=1e-10)
    assert LOG_HAAR_MASS == pytest.approx(math.log(mass))


def test_log_density_integrates_to_one_over_se3():
    # Importance sampling in exponential coordinates, independent of the quaternion/ACG machinery:
    # R = R* Exp(ω), ω ~ N(0, 4 Σ_ωω) (GTSAM covariance), t ~ N(t*, 4 R*Σ_vv R*ᵀ), so the proposal is twice
    # as wide as the posterior. ∫ p dμ dt = E[p(R, t) J(ω) 1{|ω| < π} / g(ω, t)], J = dμ/d³ω (Haar, mass π²).
    # Tolerance: 4 standard errors of the two independent Monte-Carlo estimates (this one and AMIS's Ẑ).
    x3d, x2d, w2d, K, _ = make_problem(2, 32, sigma=1.0, seed=21)
    post = sample_posterior(x3d, x2d, w2d, K, 2048, generator=torch.Generator().manual_seed(0))
    assert post.valid.all()
    rng = np.random.default_rng(1)
    M = 40_000
    for b in range(2):
        cov = post.covariance[b].numpy()
        Rm, tm = post.T_mode[b, :3, :3].numpy(), post.T_mode[b, :3, 3].numpy()
        cov_w = 4 * cov[:3, :3]
        cov_t = 4 * Rm @ cov[3:, 3:] @ Rm.T
        w = rng.multivariate_normal(np.zeros(3), cov_w, size=M)
        t = rng.multivariate_normal(tm, cov_t, size=M)
        T = np.zeros((M, 4, 4))
        T[:, :3, :3] = Rm @ so3_exp(w)
        T[:, :3, 3] = t
        T[:, 3, 3] = 1
        log_g = _mvn_logpdf(w, np.zeros(3), cov_w) + _mvn_logpdf(t, tm, cov_t)
        xs = [a[b : b + 1] for a in (x3d, x2d, w2d, K)]
        log_p = log_density_at(torch.from_numpy(T)[:, None], *xs, post.log_normalizer[b : b + 1])[
            :, 0
        ].numpy()
        theta = np.linalg.norm(w, axis=-1)
        ratio = np.where(theta < math.pi, np.exp(log_p - log_g) * _haar_density_in_exp_coords(theta), 0.0)
        integral, se_is = ratio.mean(), ratio.std() / math.sqrt(M)
        lw = post.log_weights[:, b]
        ess = 1.0 / torch.exp(2 * lw).sum().item()
        se_amis = math.sqrt(1.0 / ess)
        assert abs(integral - 1) < 4 * math.hypot(se_is, se_amis), (integral, se_is, se_amis)


def _mvn_logpdf(x, mean, cov):
    d = x - mean
    L = np.linalg.cholesky(cov)
    z = np.linalg.solve(L, d.T).T
    return -0.5 * (z**2).sum(-1) - np.log(np.diag(L)).sum() - 1.5 * math.log(2 * math.pi)


def test_distribution_fields_are_consistent():
    x3d, x2d, w2d, K, y_true = make_problem(2, 64, sigma=0.5, seed=22, dtype=torch.float32)
    dists = pose_distribution(
        x3d, x2d, w2d, K, 1024, obj_ids=[3, 5], scores=[0.9, 0.4], generator=torch.Generator().manual_seed(2)
    )
    post = sample_posterior(x3d, x2d, w2d, K, 1024, generator=torch.Generator().manual_seed(2))
    for b, d in enumerate(dists):
        assert d.obj_id == [3, 5][b] and d.score == pytest.approx([0.9, 0.4][b])
        assert d.samples.shape == (1024, 4, 4) and d.num_samples == 1024
        # log_density = −f − log Ẑ + log 2, re-evaluated at the stored 4x4 samples in float64. Sampling
        # evaluates f in float32: projections of ~100 px carry ~1e-5 px rounding, which moves f (64 points,
        # residuals ~1) by a few 1e-3 (measured max 3e-3); a wrong log 2 or log K would be >= 0.69.
        xs = [a[b : b + 1] for a in (x3d, x2d, w2d, K)]
        again = log_density_at(torch.tensor(d.samples)[:, None], *xs, post.log_normalizer[b : b + 1])
        np.testing.assert_allclose(again[:, 0].numpy(), d.log_density, rtol=1e-5, atol=1e-2)
        # The mode has the highest density and is near the truth.
        assert d.cost_at_mode <= post.cost[:, b].min().item() + 1e-3
        assert np.linalg.norm(d.mode[:3, 3] - y_true[b, :3].numpy()) < 0.01
        # Weighted covariance of the samples in GTSAM tangent coordinates ≈ the Laplace covariance
        # (ESS ≈ 500: ~6 % standard error on each variance; 25 % tolerance).
        xi = se3_log(invert_pose(d.mode) @ d.samples)
        mean = (d.weights[:, None] * xi).sum(0)
        cov = np.einsum("k,ki,kj->ij", d.weights, xi - mean, xi - mean)
        np.testing.assert_allclose(np.diag(cov), np.diag(d.covariance), rtol=0.25)


def test_distributions_round_trip_through_a_file(tmp_path):
    x3d, x2d, w2d, K, _ = make_problem(3, 16, seed=23, dtype=torch.float32)
    gen = torch.Generator().manual_seed(3)
    dists = pose_distribution(x3d, x2d, w2d, K, 64, obj_ids=[1, 2, 1], generator=gen)
    dets = [DetectionDistribution(scene_id=7, im_id=i, distribution=d) for i, d in enumerate(dists)]
    path = tmp_path / "dists.npz"
    save_distributions(path, dets)
    back = load_distributions(path)
    assert len(back) == 3
    for a, b in zip(dets, back, strict=True):
        assert (b.scene_id, b.im_id, b.distribution.obj_id) == (a.scene_id, a.im_id, a.distribution.obj_id)
        for field in ("mode", "covariance", "samples", "log_weights", "log_density", "bbox"):
            np.testing.assert_array_equal(getattr(b.distribution, field), getattr(a.distribution, field))
        assert b.distribution.cost_at_mode == a.distribution.cost_at_mode


def test_hdr_levels_extremes_and_calibration():
    # 96 problems with Gaussian pixel noise and the matching weights 1/σ: the posterior is the exact
    # Bayesian posterior (flat prior, nearly linear model), so the true pose falls in the α-HDR with
    # frequency ≈ α. Binomial standard error with 96 problems ≤ 0.051: tolerance 0.16 (≈ 3 SE) still
    # rejects a distribution √8 too broad (no train/test weight correction), for which ~all 50 % levels are
    # < 0.5.
    B = 96
    x3d, x2d, w2d, K, y_true = make_problem(B, 16, sigma=1.0, seed=24, dtype=torch.float32)
    dists = pose_distribution(x3d, x2d, w2d, K, 512, generator=torch.Generator().manual_seed(4))
    T_true = yvec_to_matrix(y_true.double())
    levels = hdr_levels(dists, T_true, x3d, x2d, w2d, K)
    assert levels.shape == (B,) and np.all((levels >= 0) & (levels <= 1 + 1e-9))
    for alpha in (0.5, 0.9):
        assert abs(np.mean(levels <= alpha) - alpha) < 0.16, (alpha, np.mean(levels <= alpha))
    broad = hdr_levels(dists, T_true, x3d, x2d, w2d / math.sqrt(8), K)
    assert np.mean(broad <= 0.5) < np.mean(levels <= 0.5)
    # The mode is in every HDR; a pose 20 cm off is in none.
    d = dists[0]
    assert hdr_level(d, float(d.log_density.max()) + 1.0) == 0.0
    far = T_true.clone()
    far[:, 2, 3] += 0.2
    assert np.all(hdr_levels(dists, far, x3d, x2d, w2d, K) > 0.999)


def test_train_point_count_correction_scales_the_weights():
    # n_train_points = N/4 means w was normalised over 4x fewer points in training: w ← 2w, so the
    # distribution equals the one from 2w given directly, and its covariance is 4x smaller (cost ∝ w²).
    x3d, x2d, w2d, K, _ = make_problem(1, 64, sigma=1.0, seed=25)
    kw = dict(generator=None, options=DistributionOptions(solver=_f64_solver()))
    plain = pose_distribution(x3d, x2d, w2d, K, 32, **kw)[0]
    corrected = pose_distribution(x3d, x2d, w2d, K, 32, n_train_points=16, **kw)[0]
    direct = pose_distribution(x3d, x2d, 2 * w2d, K, 32, **kw)[0]
    np.testing.assert_allclose(corrected.covariance, direct.covariance, rtol=1e-9)
    np.testing.assert_allclose(corrected.covariance, plain.covariance / 4, rtol=1e-3)
    with pytest.raises(InputError, match="n_train_points"):
        pose_distribution(x3d, x2d, w2d, K, 32, n_train_points=0)


def _f64_solver():
    from eprogdr.pnp.solve import SolverOptions

    return SolverOptions(compute_dtype=torch.float64)


def test_degenerate_rois_raise_or_are_flagged_never_nan():
    x3d, x2d, w2d, K, _ = make_problem(3, 16, seed=26, dtype=torch.float32)
    w2d = w2d.clone()
    w2d[1] = 0.0
    with pytest.raises(InputError, match=r"RoI 1: all weights are zero"):
        pose_distribution(x3d, x2d, w2d, K, 32)
    out = pose_distribution(x3d, x2d, w2d, K, 32, options=DistributionOptions(on_invalid="none"))
    assert out[1] is None and out[0] is not None and out[2] is not None
    assert all(np.isfinite(d.log_density).all() for d in (out[0], out[2]))
    with pytest.raises(InputError, match=r"dists: no distribution for RoIs \[1\]"):
        hdr_levels(out, torch.eye(4, dtype=F64).expand(3, 4, 4), x3d, x2d, w2d, K)
    flat = x3d.clone()
    flat[2, :, 1:] = 0.0  # collinear object points
    with pytest.raises(InputError, match=r"RoI 2: 3D points are collinear"):
        pose_distribution(flat, x2d, w2d, K, 32)
    nan_x2d = x2d.clone()
    nan_x2d[0, 3, 0] = float("nan")
    with pytest.raises(InputError, match="x2d"):
        pose_distribution(x3d, nan_x2d, w2d, K, 32)


def test_metadata_arguments_are_checked():
    x3d, x2d, w2d, K, _ = make_problem(2, 16, seed=27, dtype=torch.float32)
    with pytest.raises(InputError, match="obj_ids"):
        pose_distribution(x3d, x2d, w2d, K, 16, obj_ids=[1, 2, 3])
    with pytest.raises(InputError, match="scores"):
        pose_distribution(x3d, x2d, w2d, K, 16, scores=[0.5, 1.5])
    with pytest.raises(InputError, match="bboxes"):
        pose_distribution(x3d, x2d, w2d, K, 16, bboxes=np.zeros((2, 3)))
    d = pose_distribution(x3d, x2d, w2d, K, 16, bboxes=np.array([[1, 2, 30, 40], [0, 0, 10, 10]]))
    np.testing.assert_array_equal(d[0].bbox, [1, 2, 30, 40])
    with pytest.raises(InputError, match="T_true"):
        hdr_levels(d, torch.eye(4)[None], x3d, x2d, w2d, K)


def test_hdr_levels_refuse_nan_poses_and_accept_tensors_with_grad():
    # A NaN true pose used to give level 0.0 ("inside every HDR") silently, and log_density_at NaN;
    # a T_true tensor that requires grad (or lives on a GPU) failed in np.asarray.
    x3d, x2d, w2d, K, y_true = make_problem(2, 16, seed=28, dtype=torch.float32)
    dists = pose_distribution(x3d, x2d, w2d, K, 64, generator=torch.Generator().manual_seed(5))
    T_true = yvec_to_matrix(y_true.double())
    levels = hdr_levels(dists, T_true, x3d, x2d, w2d, K)
    again = hdr_levels(dists, T_true.clone().requires_grad_(True), x3d, x2d, w2d, K)
    np.testing.assert_array_equal(levels, again)
    bad = T_true.clone()
    bad[1, 0, 3] = float("nan")
    with pytest.raises(InputError, match=r"NaN or inf \(first at index \(1,\)\)") as e:
        hdr_levels(dists, bad, x3d, x2d, w2d, K)
    assert e.value.field == "T_true"
    with pytest.raises(InputError, match="NaN or inf") as e:
        log_density_at(bad, x3d, x2d, w2d, K, torch.zeros(2, dtype=F64))
    assert e.value.field == "T_cam_obj"


def test_a_depth_prior_conditions_the_samples_on_the_measured_depth():
    # noisy correspondences: the image alone leaves depth the least certain direction
    x3d, x2d, w2d, K, y_true = make_problem(2, 32, sigma=2.0, seed=5)
    gen = lambda: torch.Generator().manual_seed(4)  # noqa: E731
    mode = posterior_mode(x3d, x2d, w2d, K)
    z_true, sigma = y_true[:, 2], 0.002
    prior = DepthPrior(z_true, torch.tensor([sigma, math.inf], dtype=F64))
    mono = pose_distribution(x3d, x2d, w2d, K, 2048, generator=gen())
    fused = pose_distribution(x3d, x2d, w2d, K, 2048, generator=gen(), depth_prior=prior)
    post = sample_posterior(x3d, x2d, w2d, K, 2048, generator=gen(), depth_prior=prior)

    # the measured RoI: the mode moves onto the measured depth (the image is far less sure of it), and
    # the Laplace covariance is the image's conditioned on t_z (independent formula: information form)
    d, m = fused[0], mono[0]
    c22, z_rgb = mode.cov_internal[0, 2, 2].item(), mode.y[0, 2].item()
    z_kalman = z_rgb + c22 / (c22 + sigma**2) * (z_true[0].item() - z_rgb)
    assert d.mode[2, 3] == pytest.approx(z_kalman, abs=1e-9)
    assert abs(d.mode[2, 3] - z_true[0].item()) < 0.3 * abs(m.mode[2, 3] - z_true[0].item())
    assert np.linalg.norm(d.mode[:3, 3] - y_true[0, :3].numpy()) < np.linalg.norm(m.mode[:3, 3]
                                                                                - y_true[0, :3].numpy())
    info = torch.linalg.inv(mode.cov_internal[0].double())
    info[2, 2] += 1 / sigma**2
    np.testing.assert_allclose(post.cov_internal[0].numpy(), torch.linalg.inv(info).numpy(), rtol=1e-6,
                               atol=1e-14)

    def z_stats(dist):
        w, z = dist.weights, dist.samples[:, 2, 3]
        mean = float(np.sum(w * z))
        return mean, float(np.sqrt(np.sum(w * (z - mean) ** 2)))

    z_mean, z_sd = z_stats(d)
    _, mono_sd = z_stats(m)
    assert mono_sd > 5 * sigma  # the image alone: several times the measurement's spread
    assert abs(z_mean - z_true[0].item()) < 3 * sigma and 0.5 * sigma < z_sd < 1.2 * sigma
    # the densities are those of the conditioned posterior: −(f + prior) − log Ẑ + log 2 at the samples
    xs = [a[:1] for a in (x3d, x2d, w2d, K)]
    again = log_density_at(torch.tensor(d.samples)[:, None], *xs, post.log_normalizer[:1])[:, 0].numpy()
    prior_cost = 0.5 * ((d.samples[:, 2, 3] - z_true[0].item()) / sigma) ** 2
    # (the cost is evaluated in float32 in sampling: ~1e-4 of rounding)
    np.testing.assert_allclose(again - prior_cost, d.log_density, rtol=1e-5, atol=1e-3)
    # sigma = inf: no measurement for that RoI, exactly the image-only distribution
    np.testing.assert_array_equal(fused[1].samples, mono[1].samples)
    np.testing.assert_array_equal(fused[1].log_density, mono[1].log_density)


def test_a_depth_prior_of_the_wrong_shape_is_refused():
    x3d, x2d, w2d, K, _ = make_problem(2, 16, seed=1)
    with pytest.raises(InputError, match="depth_prior.sigma: expected \\(2,\\)"):
        DepthPrior(torch.zeros(2), torch.ones(3))
    with pytest.raises(InputError, match="depth_prior: expected finite depths"):
        DepthPrior(torch.zeros(2), torch.tensor([1.0, 0.0]))
    with pytest.raises(InputError, match="depth_prior: expected one depth per RoI \\(2\\), got 1"):
        pose_distribution(x3d, x2d, w2d, K, 16, depth_prior=DepthPrior(torch.ones(1), torch.ones(1)))


# ----------------------------------------------------------------------------------------- depth prior


def test_the_box_depth_range_holds_every_rendered_pose_of_every_demo_object():
    from scipy.spatial.transform import Rotation

    from eprogdr.render import RenderInstance, render_scene
    from eprogdr.synth.objects import demo_objects

    K = np.array([[572.4, 0, 320], [0, 573.6, 240], [0, 0, 1.0]])
    rng = np.random.default_rng(3)
    ratios = []
    for obj in demo_objects():
        for _ in range(6):
            T = np.eye(4)
            T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
            T[:3, 3] = [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(0.3, 2.0)]
            render = render_scene([RenderInstance(obj.mesh, T, 0)], K, 640, 480, amodal=False)
            hit = render.instance_index >= 0
            ys, xs = np.nonzero(hit)
            w, h = xs.max() - xs.min() + 1, ys.max() - ys.min() + 1
            for scale in (0.5, 1.0, 2.0):  # a loose box, the box, a box cut by occlusion
                r = box_depth_range(torch.tensor([[w / scale, h / scale]]), torch.tensor(K)[None],
                                    torch.tensor(obj.bbox_size)[None])
                assert float(r.z_min[0]) <= T[2, 3] <= float(r.z_max[0]), (obj.obj_id, scale)
                ratios.append(float(r.z_max[0] / r.z_min[0]))
    # a prior, not a measurement: loose, but a bounded factor of depth
    assert max(ratios) < 100


def test_with_the_depth_range_no_weight_runs_off_along_the_ray():
    # weights of a network that is unsure of every point: far along the ray the cost rises by less than
    # a unit while the volume grows as z², the case that sent a flat prior's samples tens of metres away
    x3d, x2d, w2d, K, y = make_problem(3, 64, sigma=2.0, seed=5)
    gen = torch.Generator().manual_seed(0)
    flat = sample_posterior(x3d, x2d, w2d * 0.05, K, 512, generator=gen)
    extents = torch.full((3, 3), 0.1, dtype=F64)
    box = torch.full((3, 2), 0.1 * float(K[0, 0, 0]) / 0.65, dtype=F64)
    rng = box_depth_range(box, K, extents)
    post = sample_posterior(x3d, x2d, w2d * 0.05, K, 512, generator=gen, depth_range=rng)
    w_flat, w = flat.log_weights.exp(), post.log_weights.exp()
    z_flat, z = flat.samples[..., 2], post.samples[..., 2]
    assert float((w_flat * (z_flat > float(rng.z_max.max()))).sum(0).max()) > 0.5  # the failure, reproduced
    inside = (z >= rng.z_min) & (z <= rng.z_max)
    assert float((w * ~inside).sum()) == 0.0 and bool(torch.isfinite(post.log_density[inside]).all())
    assert bool(torch.isinf(post.log_density[~inside]).all())
    assert bool(((post.y_mode[:, 2] >= rng.z_min) & (post.y_mode[:, 2] <= rng.z_max)).all())


def test_the_depth_range_is_a_proper_prior():
    r = DepthRange(torch.tensor([0.5]), torch.tensor([2.0]))
    y = torch.zeros(4, 1, 7, dtype=F64)
    y[..., 2] = torch.tensor([0.4, 0.5, 1.0, 2.5])[:, None]
    cost = r.cost(y)[:, 0]
    assert math.isinf(cost[0]) and math.isinf(cost[3])
    torch.testing.assert_close(cost[1:3], 3 * torch.log(torch.tensor([0.5, 1.0], dtype=F64)))
    # the density ∝ z⁻³ on the frustum of a box (area ∝ z²) integrates to a finite mass: uniform in log z
    mass, _ = integrate.quad(lambda z: z**2 * z**-3, 0.5, 2.0)
    assert mass == pytest.approx(math.log(4.0))
    y0 = torch.tensor([[0.1, 0.0, 4.0, 1, 0, 0, 0]], dtype=F64)
    torch.testing.assert_close(r.clamp(y0)[0, :3], torch.tensor([0.05, 0.0, 2.0], dtype=F64))
    with pytest.raises(InputError, match="depth_range"):
        DepthRange(torch.tensor([1.0]), torch.tensor([0.5]))
    with pytest.raises(InputError, match="depth_range"):
        DepthRange(torch.tensor([0.0]), torch.tensor([1.0]))
    x3d, x2d, w2d, K, _ = make_problem(2, 16)
    with pytest.raises(InputError, match="depth_range: expected one depth per RoI"):
        sample_posterior(x3d, x2d, w2d, K, 8, depth_range=r)
