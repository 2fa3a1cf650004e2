"""Adaptive multiple importance sampling (AMIS) of the PnP posterior p(y | X) ∝ exp(−f(y)), batched over RoIs.

EPro-PnP's Monte-Carlo scheme (EPro-PnP (Chen et al., CVPR 2022)): the pose y = [t (3), q_wxyz (4)] lives
on R³ × S³,
the proposal is a product of a multivariate Student-t (ν = 3) for t and an angular central Gaussian for q.

- The first proposal comes from the mode y* and the Laplace covariance Σ (6x6, EPro-PnP's internal
  parameterisation: δt, then δθ with q ← normalize(q + T(q)δθ)): t ~ t₃(t*, chol Σ_tt), and
  q ~ ACG(Λ) with Λ = (T(q*) Σ_θθ⁻¹ T(q*)ᵀ + I₄)⁻¹, trace-normalised, plus det(Λ)^{1/4}·dispersion·I.
- Each round draws its share of the samples, evaluates the cost (differentiable w.r.t. whatever ``cost_fn``
  closes over), and reweights *every* sample drawn so far against the deterministic mixture of all proposals
  so far, q_mix = Σ_k n_k q_k / Σ_k n_k: log v_j = −f(y_j) − log q_mix(y_j).
- Between rounds the proposal is refitted (without gradient) to the self-normalised weights.

Densities are w.r.t. Lebesgue on R³ × the area measure on S³ (area 2π²), so
Z = E[v] = ∫_{R³×S³} exp(−f) counts both quaternions ±q of each rotation, and
log Ẑ = logsumexp(log v) − log K.

Hand-written: no library implements AMIS over R³ × S³ with these proposals.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from eprogdr.errors import InputError
from eprogdr.pnp.angular_central_gaussian import AngularCentralGaussian, fit_acg
from eprogdr.pnp.pose_vector import quaternion_increment_matrix
from eprogdr.pnp.student_t import MultivariateStudentT, fit_student_t, safe_cholesky

CostFn = Callable[[torch.Tensor], torch.Tensor]
"""Maps poses y (M, B, 7) to costs f(y) (M, B)."""


@dataclass(frozen=True)
class AMISOptions:
    """AMIS settings (EPro-PnP defaults).

    Attributes:
        num_samples: K, total samples per RoI.
        num_iter: rounds; the samples are split as evenly as possible over them.
        df: Student-t degrees of freedom (integer).
        acg_mle_iter: fixed-point steps of the ACG refit.
        acg_dispersion: isotropic term (relative to det(Λ)^{1/4}) added to every ACG shape matrix.
        eps: relative jitter of the Student-t Cholesky factors (EPro-PnP: 1e-5).
        acg_eps: jitter of the ACG shape matrices (trace 1). EPro-PnP uses ``eps`` = 1e-5 here, which caps
            the proposal's rotation precision at ~6e-3 rad and, on sharp posteriors (N = 1024 points at 1 px
            noise), cut the effective sample size from ~150 to ~16 of 512; proposals are float64 here, so
            the jitter can be tiny.
    """

    num_samples: int = 512
    num_iter: int = 4
    df: int = 3
    acg_mle_iter: int = 3
    acg_dispersion: float = 1e-3
    eps: float = 1e-5
    acg_eps: float = 1e-12

    def __post_init__(self) -> None:
        if self.num_iter < 1:
            raise InputError(f"must be >= 1, got {self.num_iter}", field="num_iter")
        if self.num_samples < self.num_iter:
            raise InputError(f"must be >= num_iter ({self.num_iter}), got {self.num_samples}",
                             field="num_samples")


@dataclass(frozen=True, eq=False)
class ProposalParams:
    """One AMIS proposal: Student-t on t times ACG on q, batched over B RoIs."""

    translation: MultivariateStudentT
    rotation: AngularCentralGaussian

    def sample(self, num: int, generator: torch.Generator | None) -> torch.Tensor:
        """(num, B, 7) poses [t, q_wxyz]."""
        t = self.translation.sample(num, generator)
        q = self.rotation.sample(num, generator)
        return torch.cat([t, q], dim=-1)

    def log_prob(self, y: torch.Tensor) -> torch.Tensor:
        """y: (M, B, 7) -> (M, B), w.r.t. Lebesgue(R³) x area(S³)."""
        return self.translation.log_prob(y[..., :3]) + self.rotation.log_prob(y[..., 3:])


@dataclass(frozen=True, eq=False)
class AMISResult:
    """Output of :func:`amis`. K samples per RoI.

    Attributes:
        samples: (K, B, 7) poses [t, q_wxyz], no gradient.
        cost: (K, B) f(samples), with the gradient of ``cost_fn``.
        log_q_mix: (K, B) log density of the final deterministic mixture at each sample, no gradient.
        log_weights: (K, B) unnormalised log importance weights log v = −cost − log_q_mix, with gradient.
        proposals: the proposals of every round.
    """

    samples: torch.Tensor
    cost: torch.Tensor
    log_q_mix: torch.Tensor
    log_weights: torch.Tensor
    proposals: tuple[ProposalParams, ...]

    @property
    def log_normalizer(self) -> torch.Tensor:
        """(B,) log Ẑ = logsumexp(log v) − log K, the Monte-Carlo estimate of log ∫_{R³×S³} exp(−f)."""
        return torch.logsumexp(self.log_weights, dim=0) - math.log(self.log_weights.shape[0])


def initial_proposal(
    y_mode: torch.Tensor, cov_internal: torch.Tensor, options: AMISOptions
) -> ProposalParams:
    """Proposal from the mode y_mode (B, 7) and the Laplace covariance cov_internal (B, 6, 6)."""
    with torch.no_grad():
        eye4 = torch.eye(4, dtype=y_mode.dtype, device=y_mode.device)
        cov = 0.5 * (cov_internal + cov_internal.transpose(-1, -2))
        t_dist = MultivariateStudentT(y_mode[:, :3], safe_cholesky(cov[:, :3, :3], options.eps), options.df)
        rot_prec = torch.cholesky_inverse(safe_cholesky(cov[:, 3:, 3:], options.eps))
        tq = quaternion_increment_matrix(torch.nn.functional.normalize(y_mode[:, 3:], dim=-1))
        lam = torch.linalg.inv(tq @ rot_prec @ tq.transpose(-1, -2) + eye4)
        lam = lam / torch.diagonal(lam, dim1=-2, dim2=-1).sum(-1)[:, None, None]
        det = torch.linalg.det(lam).clamp_min(0.0)
        lam = lam + (det.pow(0.25) * options.acg_dispersion)[:, None, None] * eye4
        return ProposalParams(t_dist, AngularCentralGaussian.from_matrix(lam, options.acg_eps))


def _round_sizes(total: int, rounds: int) -> list[int]:
    base, extra = divmod(total, rounds)
    return [base + (1 if i < extra else 0) for i in range(rounds)]


def _refit(
    samples: torch.Tensor, log_v: torch.Tensor, old: ProposalParams, options: AMISOptions
) -> ProposalParams:
    """Refit to softmax(log v) over samples (M, B, 7); RoIs without a finite weight keep ``old``."""
    with torch.no_grad():
        finite = torch.isfinite(log_v)
        masked = torch.where(finite, log_v, torch.full_like(log_v, -math.inf))
        ok = finite.any(0)  # (B,)
        masked = torch.where(ok[None], masked, torch.zeros_like(masked))
        weights = torch.softmax(masked, dim=0)
        t_new = fit_student_t(samples[..., :3], weights, options.df, options.eps)
        r_new = fit_acg(samples[..., 3:], weights, options.acg_mle_iter, options.acg_eps,
                        options.acg_dispersion)
        if bool(ok.all()):
            return ProposalParams(t_new, r_new)
        keep = ok[:, None]
        loc = torch.where(keep, t_new.loc, old.translation.loc)
        t_tril = torch.where(keep[..., None], t_new.scale_tril, old.translation.scale_tril)
        r_tril = torch.where(keep[..., None], r_new.scale_tril, old.rotation.scale_tril)
        return ProposalParams(MultivariateStudentT(loc, t_tril, options.df), AngularCentralGaussian(r_tril))


def amis(
    cost_fn: CostFn,
    y_mode: torch.Tensor,
    cov_internal: torch.Tensor,
    options: AMISOptions = AMISOptions(),
    generator: torch.Generator | None = None,
    cost_dtype: torch.dtype | None = None,
) -> AMISResult:
    """Sample the posterior ∝ exp(−f) by deterministic-mixture AMIS.

    The proposals (4x4 and 3x3 factors, their densities, the samples) are float64 whatever the input
    dtype: they are cheap next to the cost, and sharp posteriors need the precision. The cost is
    evaluated in ``cost_dtype``.

    Args:
        cost_fn: y (M, B, 7) -> f(y) (M, B); its gradient flows into ``log_weights``.
        y_mode: (B, 7) mode [t, q_wxyz] (detached).
        cov_internal: (B, 6, 6) Laplace covariance in EPro-PnP's (δt, δθ) parameterisation.
        options: :class:`AMISOptions`.
        generator: torch.Generator on the tensors' device, for reproducible samples.
        cost_dtype: dtype of the poses handed to ``cost_fn`` (default: ``y_mode``'s).

    Returns:
        :class:`AMISResult` with K = ``options.num_samples`` samples per RoI; ``samples`` and
        ``log_q_mix`` are float64, ``cost`` and ``log_weights`` have the dtype ``cost_fn`` returns.
    """
    if y_mode.ndim != 2 or y_mode.shape[-1] != 7:
        raise InputError(f"expected (B, 7), got {tuple(y_mode.shape)}", field="y_mode")
    if cov_internal.shape != (y_mode.shape[0], 6, 6):
        raise InputError(f"expected ({y_mode.shape[0]}, 6, 6), got {tuple(cov_internal.shape)}",
                         field="cov_internal")
    cost_dtype = cost_dtype or y_mode.dtype
    y_mode = y_mode.detach().to(torch.float64)
    cov_internal = cov_internal.detach().to(torch.float64)
    sizes = _round_sizes(options.num_samples, options.num_iter)
    proposal = initial_proposal(y_mode, cov_internal, options)
    proposals: list[ProposalParams] = []
    samples: list[torch.Tensor] = []
    costs: list[torch.Tensor] = []
    # log_q[k][r]: (n_r, B) log density of proposal k at the samples of round r.
    log_q: list[list[torch.Tensor]] = []
    for i, n in enumerate(sizes):
        proposals.append(proposal)
        new_c = proposal.sample(n, generator).to(cost_dtype)
        # Keep exactly the poses the cost saw (rounded to cost_dtype), so that samples, costs and
        # proposal densities refer to the same points.
        new = new_c.to(torch.float64)
        new = torch.cat([new[..., :3], torch.nn.functional.normalize(new[..., 3:], dim=-1)], -1)
        samples.append(new)
        costs.append(cost_fn(new_c))
        with torch.no_grad():
            for k in range(i):
                log_q[k].append(proposals[k].log_prob(new))
            log_q.append([proposal.log_prob(s) for s in samples])
            counts = torch.tensor(sizes[: i + 1], dtype=torch.float64, device=y_mode.device)
            log_mix_w = (counts / counts.sum()).log()[:, None, None]  # (i+1, 1, 1)
            per_k = torch.stack([torch.cat(log_q[k], 0) for k in range(i + 1)], 0)  # (i+1, M, B)
            log_q_mix = torch.logsumexp(per_k + log_mix_w, dim=0)
        all_samples = torch.cat(samples, 0)
        if i + 1 < len(sizes):
            with torch.no_grad():
                log_v = -torch.cat(costs, 0).detach().to(torch.float64) - log_q_mix
            proposal = _refit(all_samples, log_v, proposal, options)
    cost = torch.cat(costs, 0)
    return AMISResult(
        samples=all_samples,
        cost=cost,
        log_q_mix=log_q_mix,
        log_weights=-cost - log_q_mix.to(cost.dtype),
        proposals=tuple(proposals),
    )
