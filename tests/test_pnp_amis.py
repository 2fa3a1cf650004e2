"""AMIS sampler: agreement with the Laplace estimate of log Z, reproducibility, gradients, options."""

from __future__ import annotations

import math

import pytest
import torch

from eprogdr.errors import InputError
from eprogdr.pnp.amis import AMISOptions, amis
from eprogdr.pnp.cost import evaluate_cost, huber_delta
from tests.pnp_fixtures import make_problem, solve_mode


def test_amis_log_z_agrees_with_laplace():
    # Sharp (w = 10 per pixel, 64 points), hence nearly Gaussian, posteriors: the Laplace estimate is then
    # accurate to well below the Monte-Carlo error, and the comparison checks the measure and the factor 2.
    x3d, x2d, w2d, K, y_true = make_problem(3, 64, sigma=0.1, seed=1)
    y, cost, cov, delta = solve_mode(x3d, x2d, w2d, K, y_true)

    def cost_fn(yy):
        return evaluate_cost(yy, x3d, x2d, w2d, K, delta=delta)

    res = amis(cost_fn, y, cov, AMISOptions(num_samples=4096), torch.Generator().manual_seed(0))
    # Laplace: ∫ exp(−f) over R³ x (one hemisphere of S³) ≈ exp(−f*) (2π)³ |Σ|^½ in the (δt, δθ)
    # coordinates, whose rotation part is an isometry onto the tangent space of S³; ±q double it.
    log_z_laplace = -cost + 3 * math.log(2 * math.pi) + 0.5 * torch.logdet(cov) + math.log(2.0)
    w = torch.softmax(res.log_weights, 0)
    ess = 1.0 / w.square().sum(0)
    # Delta method: the relative standard error of Ẑ = mean(v) is std(v)/mean(v)/√K ≈ √(1/ESS − 1/K).
    se = torch.sqrt(1.0 / ess - 1.0 / w.shape[0])
    assert torch.all(ess > 1000), ess
    err = (res.log_normalizer - log_z_laplace).abs()
    assert torch.all(err < 4 * se), (res.log_normalizer, log_z_laplace, se)


def test_amis_is_reproducible_and_only_weights_carry_gradient():
    x3d, x2d, w2d, K, y_true = make_problem(2, 16, seed=2)
    y, _, cov, _ = solve_mode(x3d, x2d, w2d, K, y_true)
    w2d = w2d.clone().requires_grad_(True)
    delta = huber_delta(w2d, x2d)

    def cost_fn(yy):
        return evaluate_cost(yy, x3d, x2d, w2d, K, delta=delta)

    opts = AMISOptions(num_samples=50, num_iter=3)  # 50 = 17 + 17 + 16: uneven rounds
    a = amis(cost_fn, y, cov, opts, torch.Generator().manual_seed(5))
    b = amis(cost_fn, y, cov, opts, torch.Generator().manual_seed(5))
    c = amis(cost_fn, y, cov, opts, torch.Generator().manual_seed(6))
    assert a.samples.shape == (50, 2, 7) and a.log_weights.shape == (50, 2)
    assert torch.equal(a.samples, b.samples) and torch.equal(a.log_weights, b.log_weights)
    assert not torch.equal(a.samples, c.samples)
    assert not a.samples.requires_grad and a.log_weights.requires_grad
    assert torch.allclose(a.samples[..., 3:].norm(dim=-1), torch.ones(50, 2, dtype=torch.float64))
    (grad,) = torch.autograd.grad(a.log_weights.logsumexp(0).sum(), w2d)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    assert len(a.proposals) == 3


def test_amis_refits_concentrate_the_proposal():
    # The initial proposal is built from a deliberately 10x too broad covariance; the refits must give
    # a far better effective sample size in the last round than in the first (measured: ~7-11 -> ~70-90
    # of 256). (From a 100x too broad start the first round has ESS ~1 and AMIS cannot recover.)
    x3d, x2d, w2d, K, y_true = make_problem(2, 32, seed=3)
    y, _, cov, delta = solve_mode(x3d, x2d, w2d, K, y_true)

    def cost_fn(yy):
        return evaluate_cost(yy, x3d, x2d, w2d, K, delta=delta)

    res = amis(cost_fn, y, cov * 10.0, AMISOptions(num_samples=1024), torch.Generator().manual_seed(0))
    first = res.log_weights[:256]
    last = res.log_weights[-256:]

    def ess(lw):
        w = torch.softmax(lw, 0)
        return 1.0 / w.square().sum(0)

    assert torch.all(ess(last) > 3 * ess(first)), (ess(first), ess(last))


def test_amis_rejects_bad_options_and_shapes():
    with pytest.raises(InputError, match="num_samples"):
        AMISOptions(num_samples=3, num_iter=4)
    with pytest.raises(InputError, match="num_iter"):
        AMISOptions(num_iter=0)
    y = torch.zeros(2, 7)
    with pytest.raises(InputError, match="cov_internal"):
        amis(lambda yy: yy.sum(-1), y, torch.eye(6).expand(3, 6, 6))
    with pytest.raises(InputError, match="y_mode"):
        amis(lambda yy: yy.sum(-1), torch.zeros(2, 6), torch.eye(6).expand(2, 6, 6))


def test_sample_cost_equals_evaluate_cost():
    # Includes samples with points behind the camera (z clamp) and residuals on both Huber branches.
    from eprogdr.pnp.sample_cost import sample_cost

    x3d, x2d, w2d, K, y_true = make_problem(3, 40, sigma=2.0, seed=4)
    w2d = w2d * torch.rand(w2d.shape, generator=torch.Generator().manual_seed(1), dtype=w2d.dtype)
    g = torch.Generator().manual_seed(2)
    y = y_true.expand(37, 3, 7).clone()
    y[..., :3] += 0.05 * torch.randn(37, 3, 3, generator=g, dtype=y.dtype)
    y[..., 3:] = torch.nn.functional.normalize(
        y[..., 3:] + 0.3 * torch.randn(37, 3, 4, generator=g, dtype=y.dtype), dim=-1
    )
    y[0, :, 2] = -0.5  # behind the camera
    delta = huber_delta(w2d, x2d)
    # With a gradient asked for, evaluate_cost takes its autograd path: an independent reference.
    ref = evaluate_cost(y.clone().requires_grad_(True), x3d, x2d, w2d, K, delta=delta).detach()
    fast = evaluate_cost(y, x3d, x2d, w2d, K, delta=delta)  # no gradient: the fused kernel
    assert torch.equal(fast, sample_cost(y, x3d, x2d, w2d, K, delta=delta))
    got = sample_cost(y, x3d, x2d, w2d, K, delta=delta, pairs_per_chunk=100)  # several chunks
    assert torch.allclose(got, ref, rtol=1e-10, atol=1e-9)
    got32 = sample_cost(y.float(), x3d.float(), x2d.float(), w2d.float(), K.float(), delta=delta.float())
    assert torch.allclose(got32.double(), ref, rtol=1e-4)
