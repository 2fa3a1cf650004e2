"""KL loss and derivative regulariser: gradients (gradcheck, float64), values, η, NaN handling, the layer."""

from __future__ import annotations

import math

import pytest
import torch

from eprogdr.errors import InputError
from eprogdr.pnp.amis import AMISOptions, amis
from eprogdr.pnp.cost import evaluate_cost, huber_delta
from eprogdr.pnp.kl_loss import MonteCarloPoseLoss, derivative_regularizer, kl_loss
from eprogdr.pnp.layer import EProPnP, EProPnPOptions
from eprogdr.pnp.levenberg_marquardt import LMOptions, gauss_newton_step
from tests.pnp_fixtures import make_problem, solve_mode

F64 = torch.float64


def _perturbed_gt(y_true: torch.Tensor) -> torch.Tensor:
    # A ground truth off the mode, so f(y_gt) and its gradient are not trivially zero.
    y = y_true.clone()
    y[:, :3] += torch.tensor([0.002, -0.001, 0.004], dtype=y.dtype)
    y[:, 3:] = torch.nn.functional.normalize(y[:, 3:] + 0.01, dim=-1)
    return y


def test_kl_loss_gradcheck_through_amis():
    # B = 2, N = 8. One AMIS round (no refit): with a fixed generator seed the samples are then the same
    # in every evaluation, so finite differences see exactly the function autograd differentiates —
    # f(y_gt), the sample costs and the adaptive Huber δ, all w.r.t. x3d, x2d and w2d.
    x3d, x2d, w2d, K, y_true = make_problem(2, 8, sigma=0.5, seed=11)
    y, _, cov, _ = solve_mode(x3d, x2d, w2d, K, y_true)
    y_gt = _perturbed_gt(y_true)
    opts = AMISOptions(num_samples=16, num_iter=1)

    def loss(x3d_, x2d_, w2d_):
        delta = huber_delta(w2d_, x2d_)

        def cost_fn(yy):
            return evaluate_cost(yy, x3d_, x2d_, w2d_, K, delta=delta)

        res = amis(cost_fn, y, cov, opts, torch.Generator().manual_seed(0))
        return kl_loss(cost_fn(y_gt[None])[0], res.log_weights, normalizer=2.0).loss

    inputs = tuple(a.clone().requires_grad_(True) for a in (x3d, x2d, w2d))
    assert torch.autograd.gradcheck(loss, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_kl_loss_gradcheck_with_reweighting_over_rounds():
    # Four rounds: the samples and the mixture density are held fixed (they carry no gradient by design),
    # the importance weights are re-evaluated from the inputs.
    x3d, x2d, w2d, K, y_true = make_problem(2, 8, sigma=0.5, seed=12)
    y, _, cov, delta0 = solve_mode(x3d, x2d, w2d, K, y_true)
    res = amis(
        lambda yy: evaluate_cost(yy, x3d, x2d, w2d, K, delta=delta0),
        y,
        cov,
        AMISOptions(num_samples=32),
        torch.Generator().manual_seed(1),
    )
    y_gt = _perturbed_gt(y_true)

    def loss(x3d_, x2d_, w2d_):
        delta = huber_delta(w2d_, x2d_)
        log_v = -evaluate_cost(res.samples, x3d_, x2d_, w2d_, K, delta=delta) - res.log_q_mix
        return kl_loss(evaluate_cost(y_gt[None], x3d_, x2d_, w2d_, K, delta=delta)[0], log_v).loss

    inputs = tuple(a.clone().requires_grad_(True) for a in (x3d, x2d, w2d))
    assert torch.autograd.gradcheck(loss, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_kl_loss_value_is_the_nll_and_falls_as_weights_grow():
    # On an exact fit the NLL is log Z (f(y_gt) = 0); Z ∝ |Σ|^½ and Σ ∝ 1/w², so doubling w lowers the
    # NLL by 6·log 2 (6 DoF). Tolerance: 4 × the Monte-Carlo error of the two log Ẑ (ESS > 300 each).
    x3d, x2d, w2d, K, y_true = make_problem(2, 32, sigma=0.0, weight=1.0, seed=13)
    nll = []
    for scale in (1.0, 2.0):
        w = w2d * scale
        y, cost, cov, delta = solve_mode(x3d, x2d, w, K, y_true)

        def cost_fn(yy, w=w, delta=delta):
            return evaluate_cost(yy, x3d, x2d, w, K, delta=delta)

        res = amis(cost_fn, y, cov, AMISOptions(num_samples=1024), torch.Generator().manual_seed(2))
        out = kl_loss(cost_fn(y_true[None])[0], res.log_weights)
        assert torch.allclose(out.nll, cost_fn(y_true[None])[0] + res.log_normalizer)
        assert torch.allclose(out.loss, out.nll.mean())
        nll.append(out.nll)
    assert torch.allclose(nll[0] - nll[1], torch.full((2,), 6 * math.log(2.0), dtype=F64), atol=0.25)


def test_kl_loss_zeroes_invalid_rois_without_nan_gradients():
    cost_target = torch.tensor([1.0, float("nan"), 2.0], dtype=F64, requires_grad=True)
    raw = torch.randn(8, 3, dtype=F64)
    raw[:, 2] = float("nan")
    raw[0, 0] = float("inf")
    log_v = raw.clone().requires_grad_(True)
    out = kl_loss(cost_target, log_v)
    assert out.valid.tolist() == [True, False, False]
    assert torch.isfinite(out.loss)
    out.loss.backward()
    assert torch.isfinite(cost_target.grad).all() and torch.isfinite(log_v.grad).all()
    assert cost_target.grad.tolist() == [1 / 3, 0.0, 0.0]


def test_normalizer_is_a_running_mean_held_by_the_module():
    loss = MonteCarloPoseLoss(momentum=0.01)
    cost, log_v = torch.tensor([3.0]), torch.zeros(4, 1)
    scale = torch.full((1, 2), 5.0)
    loss.train()
    out = loss(cost, log_v, scale)
    assert loss.normalizer.item() == pytest.approx(0.99 + 0.05)
    assert out.loss.item() == pytest.approx((3.0 + math.log(4) - math.log(4)) / 1.04)
    loss.eval()
    loss(cost, log_v, scale)
    assert loss.normalizer.item() == pytest.approx(1.04)
    other = MonteCarloPoseLoss()
    assert other.normalizer.item() == 1.0  # per module, no shared state
    other.load_state_dict(loss.state_dict())
    assert other.normalizer.item() == pytest.approx(1.04)


def test_derivative_regularizer_values_and_convention():
    y_gt = torch.tensor([[0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]], dtype=F64)
    reg = derivative_regularizer(y_gt.clone(), y_gt)
    assert reg.translation.item() == pytest.approx(0.0, abs=1e-12)
    assert reg.rotation.item() == pytest.approx(0.0)
    theta = 0.3
    y = y_gt.clone()
    y[0, :3] += torch.tensor([0.2, 0.0, 0.0], dtype=F64)  # d = 0.2 > β: d − β/2
    y[0, 3:] = torch.tensor([math.cos(theta / 2), 0.0, math.sin(theta / 2), 0.0], dtype=F64)
    reg = derivative_regularizer(y, y_gt)
    assert reg.translation.item() == pytest.approx(0.2 - 0.025)
    assert reg.rotation.item() == pytest.approx(1 - math.cos(theta))  # EPro-PnP's 1 − cos θ
    y[0, :3] = y_gt[0, :3] + torch.tensor([0.0, 0.03, 0.0], dtype=F64)  # d = 0.03 < β: ½d²/β
    assert derivative_regularizer(y, y_gt).translation.item() == pytest.approx(0.5 * 0.03**2 / 0.05)
    # −q is the same rotation
    y[0, 3:] = -y[0, 3:]
    assert derivative_regularizer(y, y_gt).rotation.item() == pytest.approx(1 - math.cos(theta))
    # Finite gradient at d = 0.
    y0 = y_gt.clone().requires_grad_(True)
    reg = derivative_regularizer(y0, y_gt)
    (g,) = torch.autograd.grad(reg.translation + reg.rotation, y0)
    assert torch.isfinite(g).all()


def test_derivative_regularizer_gradcheck_through_gauss_newton_step():
    x3d, x2d, w2d, K, y_true = make_problem(2, 8, sigma=0.5, seed=14)
    y, _, _, _ = solve_mode(x3d, x2d, w2d, K, y_true)
    y_gt = _perturbed_gt(y_true)

    def loss(x3d_, x2d_, w2d_):
        delta = huber_delta(w2d_, x2d_)
        y_plus = gauss_newton_step(y, x3d_, x2d_, w2d_, K, delta=delta, options=LMOptions())
        reg = derivative_regularizer(y_plus, y_gt)
        return reg.translation + reg.rotation

    inputs = tuple(a.clone().requires_grad_(True) for a in (x3d, x2d, w2d))
    assert torch.autograd.gradcheck(loss, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_layer_training_forward_backward_and_inference():
    x3d, x2d, w2d, K, y_true = make_problem(3, 32, sigma=1.0, seed=15, dtype=torch.float32)
    logits = torch.zeros(3, 32, 2, requires_grad=True)
    layer = EProPnP(EProPnPOptions(amis=AMISOptions(num_samples=128)))
    layer.train()
    scale = torch.full((3, 2), 4.0)
    w = torch.softmax(logits, dim=1) * 32.0 * w2d
    out = layer(x3d, x2d, w, K, y_true, scale=scale, generator=torch.Generator().manual_seed(0))
    assert out.valid.all()
    assert out.samples.shape == (128, 3, 7) and out.log_weights.shape == (128, 3)
    # The mode is close to the truth (1 px noise, 32 points, object ~80 px wide).
    assert (out.y[:, :3] - y_true[:, :3]).norm(dim=-1).max() < 0.02
    total = 0.2 * out.loss_kl + out.loss_t + out.loss_r
    total.backward()
    assert logits.grad is not None and torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0
    assert layer.mc_loss.normalizer.item() == pytest.approx(0.99 + 0.04)
    dists = layer.infer(x3d, x2d, w2d, K, num_samples=64, generator=torch.Generator().manual_seed(1))
    assert len(dists) == 3 and all(d.num_samples == 64 for d in dists)


def test_layer_rejects_bad_input():
    x3d, x2d, w2d, K, y_true = make_problem(1, 8, seed=16)
    layer = EProPnP()
    with pytest.raises(InputError, match="w2d"):
        layer(x3d, x2d, -w2d, K, y_true)


def test_layer_rejects_bad_ground_truth_mixed_dtypes_and_bad_bounds():
    # A NaN y_gt used to give a NaN loss_t/loss_r silently; mixed dtypes failed deep in a matmul.
    x3d, x2d, w2d, K, y_true = make_problem(2, 8, seed=17)
    layer = EProPnP(EProPnPOptions(amis=AMISOptions(num_samples=16)))
    y_nan = y_true.clone()
    y_nan[1, 0] = float("nan")
    with pytest.raises(InputError, match=r"NaN or inf \(first in RoI 1\)") as e:
        layer(x3d, x2d, w2d, K, y_nan)
    assert e.value.field == "y_gt"
    with pytest.raises(InputError, match=r"expected shape \(2, 7\)") as e:
        layer(x3d, x2d, w2d, K, y_true[:, :6])
    assert e.value.field == "y_gt"
    y_zero = y_true.clone()
    y_zero[0, 3:] = 0.0
    with pytest.raises(InputError, match="quaternion is zero in RoI 0"):
        layer(x3d, x2d, w2d, K, y_zero)
    with pytest.raises(InputError, match="expected dtype torch.float32") as e:
        layer(x3d.float(), x2d.float(), w2d.float(), K, y_true)
    assert e.value.field == "K"
    bad = torch.full((2, 2), float("nan"), dtype=F64)
    with pytest.raises(InputError, match="bounds"):
        layer(x3d, x2d, w2d, K, y_true, bounds=(bad, bad))


def test_normalizer_refuses_a_non_finite_scale():
    # η is a running mean: one NaN scale used to make it NaN for the rest of training.
    loss = MonteCarloPoseLoss()
    loss.train()
    with pytest.raises(InputError, match="η would become NaN") as e:
        loss(torch.tensor([1.0]), torch.zeros(4, 1), torch.tensor([[float("nan"), 1.0]]))
    assert e.value.field == "scale"
    assert loss.normalizer.item() == 1.0
