"""``EProPnP``: the probabilistic PnP layer as an ``nn.Module`` (EPro-PnP (Chen et al., CVPR 2022);
EPro-PnP v2 (Chen et al., arXiv:2303.12787, 2023); ``docs/pnp.md``).

Training forward (``y_gt`` given), batched over B RoIs:
1. initial pose: RSLM proposals (4 × 16 points × 3 LM iterations) plus y_gt, lowest cost wins (EPro-PnP's
   training setting);
2. trust-region LM (5 iterations) from it, without gradient → mode y*, Laplace covariance;
3. one differentiable Gauss-Newton step from y* → y⁺ (derivative regulariser);
4. AMIS around y* (samples without gradient, log-weights with gradient through the cost);
5. KL loss f(y_gt) + log Ẑ scaled by the module's running η, and the regulariser terms.

Gradients reach x3d, x2d and w2d through f(y_gt), the costs of the samples, and y⁺.
:meth:`EProPnP.infer` returns pose distributions (``pose_distribution``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from eprogdr.distribution import PoseDistribution
from eprogdr.pnp.amis import AMISOptions, amis
from eprogdr.pnp.camera import Bounds
from eprogdr.pnp.cost import evaluate_cost, huber_delta
from eprogdr.pnp.distribution import DistributionOptions, pose_distribution
from eprogdr.pnp.initialization import rslm_init, select_lowest_cost
from eprogdr.pnp.kl_loss import MonteCarloPoseLoss, derivative_regularizer
from eprogdr.pnp.levenberg_marquardt import LMOptions, levenberg_marquardt
from eprogdr.pnp.validation import check_bounds, check_inputs, check_pose_vector, check_same_dtype


@dataclass(frozen=True)
class EProPnPOptions:
    """Settings of :class:`EProPnP` (EPro-PnP 6DoF training defaults).

    Attributes:
        amis: training sampler (512 samples, 4 rounds).
        lm: training solver (trust-region LM, 5 iterations, with the GN step for y⁺).
        rslm_proposals, rslm_points, rslm_iter: RSLM initialisation (4 × 16 points × 3 iterations).
        loss_momentum: momentum of the η running mean.
        beta: smooth-L1 β of the translation regulariser (metres).
        inference: settings of :meth:`EProPnP.infer`.
    """

    amis: AMISOptions = AMISOptions()
    lm: LMOptions = LMOptions(num_iter=5)
    rslm_proposals: int = 4
    rslm_points: int = 16
    rslm_iter: int = 3
    loss_momentum: float = 0.01
    beta: float = 0.05
    inference: DistributionOptions = DistributionOptions()


@dataclass(frozen=True, eq=False)
class EProPnPOutput:
    """Training forward of :class:`EProPnP`.

    Attributes:
        y: (B, 7) mode [t, q_wxyz], detached.  y_plus: (B, 7) one GN step from it, differentiable.
        cov_internal: (B, 6, 6) Laplace covariance over [δt, δθ].
        samples: (K, B, 7) AMIS samples (float64).  log_weights: (K, B) log v, differentiable.
        cost_target: (B,) f(y_gt), differentiable.
        loss_kl: scalar KL loss (already divided by η).  loss_t, loss_r: scalar regulariser terms
            (smooth-L1 translation, 1 − cos θ rotation).
        valid: (B,) RoIs whose KL term is finite (the others contribute 0 to ``loss_kl``).
    """

    y: torch.Tensor
    y_plus: torch.Tensor
    cov_internal: torch.Tensor
    samples: torch.Tensor
    log_weights: torch.Tensor
    cost_target: torch.Tensor
    loss_kl: torch.Tensor
    loss_t: torch.Tensor
    loss_r: torch.Tensor
    valid: torch.Tensor


class EProPnP(nn.Module):
    """Batched, differentiable probabilistic PnP layer. Holds the KL loss's running η as a buffer."""

    def __init__(self, options: EProPnPOptions = EProPnPOptions()):
        super().__init__()
        self.options = options
        self.mc_loss = MonteCarloPoseLoss(momentum=options.loss_momentum)

    def forward(
        self,
        x3d: torch.Tensor,
        x2d: torch.Tensor,
        w2d: torch.Tensor,
        K: torch.Tensor,
        y_gt: torch.Tensor,
        *,
        scale: torch.Tensor | None = None,
        bounds: Bounds | None = None,
        generator: torch.Generator | None = None,
    ) -> EProPnPOutput:
        """Training forward.

        Args:
            x3d (B, N, 3) m, x2d (B, N, 2) px, w2d (B, N, 2) >= 0, K (B, 3, 3): correspondences (with grad).
            y_gt: (B, 7) ground truth [t, q_wxyz] (closest symmetric pose for symmetric objects).
            scale: the network's w2D scale (B, 2), for the η running mean (None: η is not updated).
            bounds: ``(lb, ub)`` (B, 2) each: projection clamp (crop box ± 30 output pixels in training).
            generator: torch.Generator for RSLM and AMIS.
        """
        check_inputs(x3d, x2d, w2d, K)
        # This path does not cast (gradients must reach the caller's tensors), so mixed dtypes would
        # fail deep in a matmul; a NaN y_gt would give a silently NaN loss_t/loss_r.
        check_same_dtype(x3d, x2d=x2d, w2d=w2d, K=K)
        check_bounds(bounds, x3d)
        check_pose_vector(y_gt, x3d.shape[0], "y_gt")
        o = self.options
        delta = huber_delta(w2d, x2d, o.lm.relative_delta)
        y_gt = y_gt.detach().to(x3d.dtype)
        with torch.no_grad():
            args = (x3d.detach(), x2d.detach(), w2d.detach(), K.detach())
            d0 = delta.detach()
            b0 = None if bounds is None else (bounds[0].detach(), bounds[1].detach())
            cands = [y_gt[None]]
            if o.rslm_proposals > 0:
                cands.insert(0, rslm_init(*args, delta=d0, num_proposals=o.rslm_proposals,
                                          num_points=o.rslm_points, num_iter=o.rslm_iter, lm=o.lm,
                                          bounds=b0, generator=generator))
            y0, _ = select_lowest_cost(torch.cat(cands, 0), *args, delta=d0, bounds=b0, z_min=o.lm.z_min)
        lm = levenberg_marquardt(y0, x3d, x2d, w2d, K, dataclasses.replace(o.lm, compute_gn_step=True),
                                 delta=delta, bounds=bounds)

        def cost_fn(y: torch.Tensor) -> torch.Tensor:
            return evaluate_cost(y, x3d, x2d, w2d, K, delta=delta, bounds=bounds, z_min=o.lm.z_min)

        res = amis(cost_fn, lm.y, lm.cov_internal, o.amis, generator, cost_dtype=x3d.dtype)
        cost_target = cost_fn(y_gt[None])[0]
        kl = self.mc_loss(cost_target, res.log_weights, scale)
        reg = derivative_regularizer(lm.y_plus, y_gt, o.beta)
        return EProPnPOutput(
            y=lm.y, y_plus=lm.y_plus, cov_internal=lm.cov_internal, samples=res.samples,
            log_weights=res.log_weights, cost_target=cost_target, loss_kl=kl.loss,
            loss_t=reg.translation, loss_r=reg.rotation, valid=kl.valid & lm.valid,
        )

    @torch.no_grad()
    def infer(
        self,
        x3d: torch.Tensor,
        x2d: torch.Tensor,
        w2d: torch.Tensor,
        K: torch.Tensor,
        num_samples: int | None = None,
        **kwargs,
    ) -> list[PoseDistribution | None]:
        """Pose distributions per RoI: :func:`eprogdr.pnp.pose_distribution` with ``options.inference``.

        ``num_samples`` defaults to ``options.amis.num_samples``; ``kwargs`` go to ``pose_distribution``
        (obj_ids, scores, bboxes, n_train_points, generator, bounds).
        """
        n = num_samples if num_samples is not None else self.options.amis.num_samples
        return pose_distribution(x3d, x2d, w2d, K, n, options=self.options.inference, **kwargs)
