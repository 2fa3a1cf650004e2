"""AMIS's translation proposal: the multivariate Student-t in R³ (density vs scipy, samples, fit)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats

from eprogdr.errors import InputError
from eprogdr.pnp.student_t import MultivariateStudentT, fit_student_t, safe_cholesky

F64 = torch.float64


def _random_spd(d: int, eigenvalues, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    Q, _ = torch.linalg.qr(torch.randn(d, d, generator=g, dtype=F64))
    return Q @ torch.diag(torch.tensor(eigenvalues, dtype=F64)) @ Q.T


def test_student_t_log_prob_matches_scipy():
    S = _random_spd(3, [4e-4, 1e-4, 2.5e-5], 6)
    loc = torch.tensor([0.01, -0.02, 0.7], dtype=F64)
    dist = MultivariateStudentT(loc[None], torch.linalg.cholesky(S)[None], df=3)
    x = loc + 0.03 * torch.randn(50, 1, 3, dtype=F64, generator=torch.Generator().manual_seed(7))
    ref = stats.multivariate_t(loc=loc.numpy(), shape=S.numpy(), df=3).logpdf(x[:, 0].numpy())
    np.testing.assert_allclose(dist.log_prob(x)[:, 0].numpy(), ref, rtol=1e-10)


def test_student_t_samples_follow_the_distribution():
    # m/d = (x−μ)ᵀS⁻¹(x−μ)/d follows the F(d, ν) distribution; Kolmogorov-Smirnov on 20k samples.
    S = _random_spd(3, [1.0, 0.2, 0.05], 8)
    dist = MultivariateStudentT(torch.zeros(1, 3, dtype=F64), torch.linalg.cholesky(S)[None], df=3)
    x = dist.sample(20_000, torch.Generator().manual_seed(9))[:, 0]
    m = torch.einsum("ni,ij,nj->n", x, torch.linalg.inv(S), x).numpy() / 3
    assert stats.kstest(m, stats.f(3, 3).cdf).pvalue > 1e-3


def test_student_t_weighted_fit_uses_weighted_moments():
    g = torch.Generator().manual_seed(10)
    x = torch.randn(200, 2, 3, generator=g, dtype=F64)
    w = torch.softmax(torch.randn(200, 2, generator=g, dtype=F64), 0)
    fit = fit_student_t(x, w, df=3, eps=0.0)
    for b in range(2):
        xb, wb = x[:, b].numpy(), w[:, b].numpy()
        mean = (wb[:, None] * xb).sum(0)
        cov = np.einsum("n,ni,nj->ij", wb, xb - mean, xb - mean)
        np.testing.assert_allclose(fit.loc[b].numpy(), mean, rtol=1e-12)
        scale = (fit.scale_tril[b] @ fit.scale_tril[b].T).numpy()
        np.testing.assert_allclose(scale, cov, rtol=1e-9, atol=1e-14)


def test_safe_cholesky_never_fails():
    bad = torch.stack(
        [
            torch.zeros(3, 3, dtype=F64),
            torch.full((3, 3), float("nan"), dtype=F64),
            torch.diag(torch.tensor([1.0, 2.0, 3.0], dtype=F64)),
        ]
    )
    L = safe_cholesky(bad)
    assert torch.isfinite(L).all()
    assert torch.allclose(L[2] @ L[2].T, bad[2], rtol=1e-4)


def test_student_t_rejects_bad_parameters():
    with pytest.raises(InputError, match="df"):
        MultivariateStudentT(torch.zeros(1, 3), torch.eye(3)[None], df=2.5)
    with pytest.raises(InputError, match="scale_tril"):
        MultivariateStudentT(torch.zeros(1, 3), torch.eye(2)[None])
