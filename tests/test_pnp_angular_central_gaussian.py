"""AMIS's rotation proposal: the angular central Gaussian on S³ (density, antipodal symmetry, fit)."""

from __future__ import annotations

import math

import pytest
import torch

from eprogdr.errors import InputError
from eprogdr.pnp.angular_central_gaussian import AngularCentralGaussian, fit_acg

F64 = torch.float64


def _random_spd(d: int, eigenvalues, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    Q, _ = torch.linalg.qr(torch.randn(d, d, generator=g, dtype=F64))
    return Q @ torch.diag(torch.tensor(eigenvalues, dtype=F64)) @ Q.T


def test_acg_density_integrates_to_one_on_s3():
    # Uniform samples on S³ have density 1/(2π²) w.r.t. area, so E[p(x)]·2π² = ∫ p dA = 1.
    # Condition number 5: p/uniform stays moderate, so 400k samples give a standard error near 0.3 %.
    lam = torch.stack([_random_spd(4, [1.0, 0.5, 0.3, 0.2], 0), torch.eye(4, dtype=F64)])
    acg = AngularCentralGaussian.from_matrix(lam)
    g = torch.Generator().manual_seed(1)
    x = torch.nn.functional.normalize(torch.randn(400_000, 2, 4, generator=g, dtype=F64), dim=-1)
    ratio = acg.log_prob(x).exp() * (2 * math.pi**2)
    mean, se = ratio.mean(0), ratio.std(0) / math.sqrt(x.shape[0])
    assert torch.all((mean - 1).abs() < 4 * se), (mean, se)
    # Λ = I is the uniform distribution: exactly 1/(2π²) everywhere.
    assert torch.allclose(ratio[:, 1], torch.ones_like(ratio[:, 1]))


def test_acg_is_antipodal_and_scale_invariant():
    lam = _random_spd(4, [2.0, 1.0, 0.1, 0.01], 2)[None]
    x = torch.nn.functional.normalize(torch.randn(100, 1, 4, dtype=F64), dim=-1)
    a = AngularCentralGaussian.from_matrix(lam)
    b = AngularCentralGaussian.from_matrix(7.0 * lam)
    assert torch.allclose(a.log_prob(x), a.log_prob(-x))
    assert torch.allclose(a.log_prob(x), b.log_prob(x))


def test_acg_samples_and_weighted_fit_recover_the_shape_matrix():
    # Samples of two different ACGs; weight 1 on the first set, 0 on the second: the weighted
    # fixed-point MLE (run to convergence, no dispersion) must recover the first Λ (trace 1).
    lam1 = _random_spd(4, [1.0, 0.3, 0.1, 0.05], 3)
    lam2 = _random_spd(4, [1.0, 0.9, 0.8, 0.7], 4)
    gen = torch.Generator().manual_seed(5)
    n = 20_000
    x1 = AngularCentralGaussian.from_matrix(lam1[None]).sample(n, gen)
    x2 = AngularCentralGaussian.from_matrix(lam2[None]).sample(n, gen)
    x = torch.cat([x1, x2], 0)
    w = torch.cat([torch.full((n, 1), 1.0 / n, dtype=F64), torch.zeros(n, 1, dtype=F64)], 0)
    fit = fit_acg(x, w, num_iter=100, dispersion=0.0)
    lam_fit = fit.scale_tril[0] @ fit.scale_tril[0].T
    lam_fit = lam_fit / lam_fit.trace()
    lam_true = lam1 / lam1.trace()
    # Entries are O(0.1-0.5); the MLE's standard error with 20k samples is ~ 1 % of that.
    assert torch.allclose(lam_fit, lam_true, atol=0.02), (lam_fit, lam_true)


def test_acg_rejects_a_bad_shape_matrix():
    with pytest.raises(InputError, match="scale_tril"):
        AngularCentralGaussian(torch.eye(3)[None])
