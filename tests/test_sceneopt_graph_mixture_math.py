"""Mixture residual math and the mixture CustomFactor of the solver core."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from eprogdr.geometry import se3_exp
from sceneopt.graph.factors.custom_mixture import mixture_custom_factor
from sceneopt.graph.factors.mixture_math import (
    DAMPING_D,
    between_errors,
    mixture_nll,
    mixture_residual,
    whiten,
)
from sceneopt.graph.factors.mixture_model import DetectionMixture, stack_mixtures

C, O = gtsam.symbol("c", 0), gtsam.symbol("o", 0)


def _mixture(rng: np.random.Generator, k: int = 3, spread: float = 0.2) -> DetectionMixture:
    Z = se3_exp(rng.normal(size=(k, 6)) * spread)
    A = rng.normal(size=(k, 6, 6)) * 0.05
    covs = A @ np.swapaxes(A, 1, 2) + 0.01 * np.eye(6)
    L = np.linalg.cholesky(covs)
    w = rng.dirichlet(np.ones(k))
    logc = np.log(w) - np.log(np.diagonal(L, axis1=1, axis2=2)).sum(1)
    return DetectionMixture(0, Z, covs, np.linalg.inv(L), logc, w)


def test_between_errors_match_gtsam_between_factor():
    rng = np.random.default_rng(0)
    mix = _mixture(rng)
    T_wc, T_wo = se3_exp(rng.normal(size=6) * 0.5), se3_exp(rng.normal(size=6) * 0.5)
    e, H_cam, H_obj = between_errors(T_wc[None], T_wo[None], mix.Z[None])
    for k in range(mix.num_components):
        f = gtsam.BetweenFactorPose3(C, O, gtsam.Pose3(mix.Z[k]), gtsam.noiseModel.Unit.Create(6))
        v = gtsam.Values()
        v.insert(C, gtsam.Pose3(T_wc))
        v.insert(O, gtsam.Pose3(T_wo))
        np.testing.assert_allclose(e[0, k], f.unwhitenedError(v), atol=1e-12)
        A, _ = f.linearize(v).jacobian()
        np.testing.assert_allclose(np.concatenate([H_cam[0, k], H_obj[0, k]], 1), A, atol=1e-10)


@pytest.mark.parametrize("seed", range(4))
def test_max_sum_half_squared_norm_is_exact_gmm_nll_plus_constant(seed):
    rng = np.random.default_rng(seed)
    mix = _mixture(rng, k=4)
    consts = []
    for _ in range(5):
        T_wc, T_wo = se3_exp(rng.normal(size=6) * 0.3), se3_exp(rng.normal(size=6) * 0.3)
        e, _, _ = between_errors(T_wc[None], T_wo[None], mix.Z[None], jacobians=False)
        out = mixture_residual(
            whiten(e, mix.sqrt_info[None]), mix.log_c[None], np.ones((1, 4), bool), "max-sum"
        )
        assert np.isclose(out.error[0], 0.5 * out.residual[0] @ out.residual[0])
        consts.append(out.error[0] - mixture_nll(e, mix.covariance[None], mix.weights[None])[0])
    # The constant: log(γ + D) − 3 log 2π with γ = K max c_k — independent of the poses.
    expected = np.log(4 * np.exp(mix.log_c.max()) + DAMPING_D) - 3.0 * np.log(2 * np.pi)
    np.testing.assert_allclose(consts, expected, rtol=0, atol=1e-9)


def test_max_mixture_error_is_best_component_nll():
    rng = np.random.default_rng(5)
    mix = _mixture(rng)
    e, _, _ = between_errors(np.eye(4)[None], se3_exp(rng.normal(size=6) * 0.2)[None], mix.Z[None], False)
    r = whiten(e, mix.sqrt_info[None])
    out = mixture_residual(r, mix.log_c[None], np.ones((1, 3), bool), "max")
    a = mix.log_c - 0.5 * np.sum(r[0] ** 2, -1)
    assert np.isclose(out.error[0], -a.max() + mix.log_c.max())
    assert out.active[0] == np.argmax(a)


@pytest.mark.parametrize("kind", ["max-sum", "max"])
@pytest.mark.parametrize("fixed_camera", [False, True])
def test_custom_factor_jacobian_matches_finite_differences(kind, fixed_camera):
    rng = np.random.default_rng(7)
    mix = _mixture(rng)
    T_wc, T_wo = se3_exp(rng.normal(size=6) * 0.3), se3_exp(rng.normal(size=6) * 0.3)
    T_wo = T_wc @ mix.Z[1] @ se3_exp(rng.normal(size=6) * 0.05)  # between two components
    if fixed_camera:
        f = mixture_custom_factor(kind, mix, O, T_world_cam=T_wc)
    else:
        f = mixture_custom_factor(kind, mix, O, cam_key=C)

    def values(d: np.ndarray) -> gtsam.Values:
        v = gtsam.Values()
        if not fixed_camera:
            v.insert(C, gtsam.Pose3(T_wc @ se3_exp(d[:6])))
        v.insert(O, gtsam.Pose3(T_wo @ se3_exp(d[-6:])))
        return v

    n = 6 if fixed_camera else 12
    A, b = f.linearize(values(np.zeros(n))).jacobian()
    Jn = np.zeros((7, n))
    for i in range(n):
        d = np.zeros(n)
        d[i] = 1e-6
        Jn[:, i] = (f.unwhitenedError(values(d)) - f.unwhitenedError(values(-d))) / 2e-6
    np.testing.assert_allclose(A, Jn, atol=1e-6)
    np.testing.assert_allclose(-b, f.unwhitenedError(values(np.zeros(n))), atol=1e-12)


def test_batched_residuals_equal_per_factor_evaluation():
    rng = np.random.default_rng(11)
    mixes = [_mixture(rng, k) for k in (1, 2, 3, 4)]
    batch = stack_mixtures(mixes)
    T_wc = se3_exp(rng.normal(size=(4, 6)) * 0.3)
    T_wo = se3_exp(rng.normal(size=(4, 6)) * 0.3)
    e, Hc, Ho = between_errors(T_wc, T_wo, batch.Z)
    J = batch.sqrt_info @ np.concatenate([Hc, Ho], -1)
    out = mixture_residual(whiten(e, batch.sqrt_info), batch.log_c, batch.valid, "max-sum", J)
    for n, mix in enumerate(mixes):
        f = mixture_custom_factor("max-sum", mix, O, C)
        v = gtsam.Values()
        v.insert(C, gtsam.Pose3(T_wc[n]))
        v.insert(O, gtsam.Pose3(T_wo[n]))
        A, b = f.linearize(v).jacobian()
        np.testing.assert_allclose(out.residual[n], -b, atol=1e-12)
        np.testing.assert_allclose(out.jacobian[n], A, atol=1e-10)
        np.testing.assert_allclose(out.responsibilities[n].sum(), 1.0)
        assert np.all(out.responsibilities[n, mix.num_components :] == 0)
    assert out.residual[0, 6] == 0.0  # K = 1: ρ = 0



@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # the inf − inf being tested
def test_non_finite_mixture_terms_are_zeroed_flagged_and_reported():
    from sceneopt.graph.estimate_report import NonFiniteTally, nonfinite_notes

    rng = np.random.default_rng(3)
    r = rng.normal(size=(3, 2, 6))
    J = rng.normal(size=(3, 2, 6, 12))
    log_c = np.zeros((3, 2))
    log_c[1, 1] = np.inf  # an overflowed scale: ρ² = 2(log(γ + D) − log Σ) is inf − inf
    out = mixture_residual(r, log_c, np.ones((3, 2), bool), "max-sum", J)
    assert out.nonfinite.tolist() == [False, True, False]
    assert np.isfinite(out.residual).all() and np.isfinite(out.jacobian).all()
    assert out.residual[1, 6] == 0.0 and np.all(out.jacobian[1, 6] == 0.0)
    tally = NonFiniteTally()
    tally.add(out)
    tally.add(mixture_residual(r, np.zeros((3, 2)), np.ones((3, 2), bool), "max-sum", J))
    notes = nonfinite_notes(out, [10, 11, 12], tally)
    assert notes == [
        "non-finite mixture terms set to 0 in 1 of 2 evaluations (at most 1 detections at once)",
        "non-finite mixture term set to 0 at the solution for detections [11]",
    ]
