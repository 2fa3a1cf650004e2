"""EPro-PnP's training losses (EPro-PnP (Chen et al., CVPR 2022); EPro-PnP v2 (Chen et al.,
arXiv:2303.12787, 2023)): the Monte-Carlo KL loss and the
derivative regulariser.

KL loss. For one RoI the negative log-likelihood of the ground truth under p(y | X) = exp(−f(y)) / Z is
f(y_gt) + log Z, with Z = ∫_{R³×S³} exp(−f) estimated by AMIS as Ẑ = (1/K) Σ_j v_j. So

    L_KL = mean_b [ f_b(y_gt) + logsumexp_j log v_{j,b} − log K ] / η,

where η is an exponential moving average (momentum 0.01, initial 1) of the mean w2D scale, held as a buffer
by :class:`MonteCarloPoseLoss` (not a global). The − log K term does not change the gradient; it makes the
value the actual NLL estimate (w.r.t. Lebesgue on R³ × the area measure on S³; on SO(3) with the Haar
measure of total mass π² the NLL is smaller by log 2).

Non-finite per-RoI terms (a degenerate RoI) are set to 0, as EPro-PnP does, but not silently: the functions
return the per-RoI validity mask with the loss.

Derivative regulariser. y⁺ is one differentiable Gauss-Newton step from the detached mode
(``levenberg_marquardt.gauss_newton_step``). With d = ‖t⁺ − t_gt‖ (metres) and θ the rotation angle between
q⁺ and q_gt:

    L_t = smooth_L1_β(d) = ½d²/β if d < β else d − ½β,  β = 0.05 m;
    L_r = 2 (1 − ⟨q⁺, q_gt⟩²) = 1 − cos θ.

The rotation term follows EPro-PnP (v1b/v2): 1 − cos θ, *twice* GDRNPP's ``angular_distance_rot``
(1 − cos θ)/2 (GDRNPP's code, github.com/shanice-l/gdrnpp_bop2022). For symmetric objects pass the closest
symmetric y_gt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from eprogdr.errors import InputError


@dataclass(frozen=True, eq=False)
class KLLoss:
    """loss: scalar (mean over all B RoIs of the per-RoI NLL, invalid ones counting 0, divided by η);
    nll: (B,) per-RoI NLL estimate (0 where invalid); valid: (B,) bool."""

    loss: torch.Tensor
    nll: torch.Tensor
    valid: torch.Tensor


def kl_loss(
    cost_target: torch.Tensor,
    log_weights: torch.Tensor,
    normalizer: float | torch.Tensor = 1.0,
) -> KLLoss:
    """Monte-Carlo KL (NLL) loss.

    Args:
        cost_target: (B,) f(y_gt), differentiable (e.g. ``evaluate_cost(y_gt[None], ...)[0]``).
        log_weights: (K, B) unnormalised AMIS log importance weights log v = −f(y_j) − log q_mix(y_j),
            differentiable through f.
        normalizer: η, the scale normaliser (see :class:`MonteCarloPoseLoss`).

    Returns:
        :class:`KLLoss`; ``loss`` is the batch mean (invalid RoIs count as 0, as in EPro-PnP).
    """
    k = log_weights.shape[0]
    neg_inf = torch.full_like(log_weights, -math.inf)
    finite_w = torch.isfinite(log_weights)
    # Masking the inputs (not only the output) keeps NaN out of the backward pass of valid RoIs.
    safe_w = torch.where(finite_w, log_weights, neg_inf)
    valid = finite_w.any(0) & torch.isfinite(cost_target)
    safe_w = torch.where(valid[None], safe_w, torch.zeros_like(safe_w))
    safe_cost = torch.where(valid, cost_target, torch.zeros_like(cost_target))
    nll = safe_cost + torch.logsumexp(safe_w, dim=0) - math.log(k)
    nll = torch.where(valid, nll, torch.zeros_like(nll))
    return KLLoss(loss=nll.mean() / normalizer, nll=nll, valid=valid)


class MonteCarloPoseLoss(nn.Module):
    """:func:`kl_loss` with η, the running mean of ``scale.detach().mean()`` (momentum 0.01, initial 1.0).

    η is a buffer: it is saved in the state dict and moves with the module; it is updated only in training
    mode and only when ``scale`` is given. Costs grow with scale², so dividing by η keeps gradients stable.
    """

    normalizer: torch.Tensor

    def __init__(self, momentum: float = 0.01, initial: float = 1.0):
        super().__init__()
        self.momentum = float(momentum)
        self.register_buffer("normalizer", torch.tensor(float(initial)))

    def forward(
        self, cost_target: torch.Tensor, log_weights: torch.Tensor, scale: torch.Tensor | None = None
    ) -> KLLoss:
        """cost_target (B,), log_weights (K, B), scale (B, 2) or any shape: the network's w2D scale."""
        if self.training and scale is not None:
            # One non-finite scale would make η NaN for the rest of training (it is a running mean).
            if not bool(torch.isfinite(scale.detach()).all()):
                raise InputError("contains NaN or inf; the running normaliser η would become NaN",
                                 field="scale")
            with torch.no_grad():
                value = scale.detach().mean().to(self.normalizer)
                self.normalizer.mul_(1.0 - self.momentum).add_(self.momentum * value)
        return kl_loss(cost_target, log_weights, self.normalizer)


@dataclass(frozen=True, eq=False)
class RegularizerLoss:
    """translation, rotation: scalar batch means; see the module docstring for the definitions."""

    translation: torch.Tensor
    rotation: torch.Tensor


def derivative_regularizer(y_plus: torch.Tensor, y_gt: torch.Tensor, beta: float = 0.05) -> RegularizerLoss:
    """y_plus, y_gt: (B, 7) = [t (m), q_wxyz] -> smooth-L1(‖t⁺ − t_gt‖, β) and 1 − cos θ, batch means."""
    diff = y_plus[..., :3] - y_gt[..., :3]
    # sqrt(Σd² + tiny) instead of a norm: finite gradient at d = 0 (the inlier branch is quadratic anyway).
    dist = torch.sqrt(diff.square().sum(-1) + torch.finfo(diff.dtype).tiny)
    loss_t = torch.where(dist < beta, 0.5 * dist.square() / beta, dist - 0.5 * beta)
    q1 = nn.functional.normalize(y_plus[..., 3:], dim=-1)
    q2 = nn.functional.normalize(y_gt[..., 3:], dim=-1)
    loss_r = 2.0 * (1.0 - (q1 * q2).sum(-1).square())
    return RegularizerLoss(translation=loss_t.mean(), rotation=loss_r.mean())
