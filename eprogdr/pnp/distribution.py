"""Pose distributions from 2D-3D correspondences: the mode (``solve_pnp``), AMIS samples, normalised
importance weights and normalised log-densities, per RoI, as :class:`eprogdr.distribution.PoseDistribution`.

Measures and normalisation (the contract of ``docs/conventions.md``):

- AMIS works on y = [t, q] ∈ R³ × S³ and estimates Z = ∫_{R³×S³} exp(−f) dt dA(q), with dA the area
  measure on S³ (total 2π²): log Ẑ = logsumexp_j(log v_j) − log K (K samples in all;
  ``docs/pnp.md``).
- ``log_density`` is w.r.t. the Haar measure μ on SO(3) times Lebesgue on R³ (t in metres, camera frame).
  **μ is normalised to total mass π²**: it is the push-forward of the area measure of S³ under q ↦ R(q),
  halved. Each rotation has two quaternions ±q with the same cost, so the density on SO(3) is twice the
  density on S³:

      log p(R, t) = −f(y) − log Ẑ + log 2.

  In exponential coordinates R = R₀ Exp(ω), |ω| < π: dμ = (1 − cos|ω|) / (4|ω|²) d³ω, which is d³ω / 8
  near ω = 0. So a density w.r.t. Lebesgue on GTSAM's tangent coordinates [ω, v] near the mode is about
  ``log_density − log 8`` (translation: d³v = d³t). The uniform distribution on SO(3) has density 1/π².
- ``log_weights`` are the self-normalised AMIS weights log_softmax(log v) (logsumexp = 0).

Train/test weight normalisation (``docs/pnp.md``): if w2D was normalised over ``n_train_points`` in
training but
over the N points given here, the weights are multiplied by √(N / n_train_points) before solving and
sampling; the cost then scales by N / n_train_points and the distribution has the width it was trained with.

HDR membership (for calibration): the α highest-density region is {p ≥ p_α} with P(p(Y) ≥ p_α) = α, so
the true pose is inside it iff ``level = P_{Y~p}(p(Y) ≥ p(y_true)) ≤ α``. :func:`hdr_level` estimates
the level with the weighted samples and their ``log_density``; :func:`hdr_levels` first evaluates the
density at the true poses from the correspondences.

Depth (``DepthPrior``): a measured depth z ± σ of each RoI's object (e.g. GDRNPP's depth refinement of
the mode against a depth image) multiplies the posterior by the Gaussian factor N(t_z; z, σ²), so the
samples are those of p(T | image, depth): the cost becomes f(y) + (t_z − z)² / (2σ²). The
correspondences alone leave depth the least constrained direction (a small, far object), so without it
the samples spread over metres along the ray. The mode and covariance become the Laplace approximation
of the conditioned posterior (a Kalman update of the image's: ``DepthPrior.start``), AMIS samples the
conditioned target from there, and ``log_density`` is normalised over it.

The depth prior (``DepthRange``): the correspondences of a weak network fix t_z least. Far along the
ray every point projects near the box centre and the Huber cost grows only linearly, so f tends to a
finite constant while the volume of poses at depth z grows as z²: under a prior uniform in t the
posterior is improper, and the samples of a diffuse w2D ran off to tens of metres (and behind the
camera). Every distribution therefore has a proper prior on its depth: the object lies in front of the
camera at a depth that its box allows, z ∈ [z_min, z_max] (``box_depth_range``), with density ∝ z⁻³
there — uniform in log z on the frustum of the box, which cancels the z² growth of the volume (the
scale-invariant prior of a distance). The cost becomes f(y) + 3 log t_z inside the range and +∞ outside.
A mode outside the range starts the sampler at the nearest bound along its ray.

Degenerate input: call-level problems (shapes, NaN, negative weights, bad K) raise ``InputError`` from
``solve_pnp``; RoIs that ``solve_pnp`` flags, or whose samples have no finite weight, raise ``InputError``
naming the RoI and the reason (``on_invalid="raise"``, the default) or give ``None`` at that position
(``on_invalid="none"``). No NaN reaches a distribution.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from eprogdr.distribution import PoseDistribution
from eprogdr.errors import InputError
from eprogdr.pnp.amis import AMISOptions, amis
from eprogdr.pnp.camera import Bounds
from eprogdr.pnp.cost import evaluate_cost, huber_delta
from eprogdr.pnp.covariance import internal_to_gtsam_covariance
from eprogdr.pnp.pose_vector import apply_increment, matrix_to_yvec, yvec_to_matrix
from eprogdr.pnp.solve import PnPSolution, SolverOptions, solve_pnp
from eprogdr.pnp.validation import check_inputs

LOG_2 = math.log(2.0)
LOG_HAAR_MASS = math.log(math.pi**2)
"""log of the total mass of the Haar measure on SO(3) used for ``log_density``."""


@dataclass(frozen=True)
class DistributionOptions:
    """Settings of :func:`pose_distribution`.

    Attributes:
        solver: mode finding (``solve_pnp``); its ``compute_dtype`` (float32 by default) is also the dtype
            of the AMIS cost evaluations.
        amis: sampler settings; ``num_samples`` is replaced by the ``num_samples`` argument.
        on_invalid: ``"raise"`` an ``InputError`` for a degenerate RoI, or return ``None`` in its place.
    """

    solver: SolverOptions = SolverOptions()
    amis: AMISOptions = AMISOptions()
    on_invalid: Literal["raise", "none"] = "raise"


@dataclass(frozen=True, eq=False)
class DepthPrior:
    """A depth measurement per RoI (module docstring): z (B,) metres, the object's measured t_z; sigma
    (B,) metres, its standard deviation (``inf``: no measurement for that RoI, z is then ignored)."""

    z: torch.Tensor
    sigma: torch.Tensor

    def __post_init__(self) -> None:
        if self.z.ndim != 1:
            raise InputError(f"expected (B,), got {tuple(self.z.shape)}", field="depth_prior.z")
        if self.sigma.shape != self.z.shape:
            raise InputError(f"expected ({self.z.shape[0]},), got {tuple(self.sigma.shape)}",
                             field="depth_prior.sigma")
        if not bool(torch.isfinite(self.z).all()) or not bool((self.sigma > 0).all()):
            raise InputError("expected finite depths and standard deviations > 0 (inf: none)",
                             field="depth_prior")

    def start(self, y: torch.Tensor, cov_internal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(y (B, 7), cov (B, 6, 6)): the Laplace approximation of the image's posterior at its mode y,
        cov_internal over [δt, δθ], conditioned on the measurement — a Kalman update (δt is additive, so
        t_z is the increment's third coordinate): where the image is sure of its depth the mode stays,
        where it is not the mode moves onto z, with the rotation and lateral position it correlates."""
        z, var = self.z.to(y), self.sigma.to(y).square()
        c = cov_internal[:, :, 2]  # Σ e_z
        gain = c / (cov_internal[:, 2, 2] + var)[:, None]  # zero where sigma = inf
        y = apply_increment(y, gain * (z - y[:, 2])[:, None])
        cov = cov_internal - gain[:, :, None] * c[:, None, :]
        return y, 0.5 * (cov + cov.transpose(-1, -2))

    def cost(self, y: torch.Tensor) -> torch.Tensor:
        """(t_z − z)² / (2σ²) of poses y (..., B, 7), in y's dtype (0 where not measured)."""
        z, sigma = self.z.to(y), self.sigma.to(y)
        return 0.5 * ((y[..., 2] - z) / sigma).square()


@dataclass(frozen=True, eq=False)
class DepthRange:
    """The proper depth prior of each RoI (module docstring): density ∝ t_z⁻³ on [z_min, z_max], zero
    outside. z_min, z_max: (B,) metres, 0 < z_min < z_max (``box_depth_range`` builds them)."""

    z_min: torch.Tensor
    z_max: torch.Tensor

    def __post_init__(self) -> None:
        if self.z_min.ndim != 1 or self.z_max.shape != self.z_min.shape:
            raise InputError(
                f"expected z_min and z_max of shape (B,), got {tuple(self.z_min.shape)} and "
                f"{tuple(self.z_max.shape)}",
                field="depth_range",
            )
        ok = torch.isfinite(self.z_min) & torch.isfinite(self.z_max) & (self.z_min > 0)
        if not bool((ok & (self.z_max > self.z_min)).all()):
            raise InputError("expected finite depths with 0 < z_min < z_max", field="depth_range")

    def cost(self, y: torch.Tensor) -> torch.Tensor:
        """3 log t_z inside the range, +inf outside, for poses y (..., B, 7), in y's dtype."""
        z = y[..., 2]
        lo, hi = self.z_min.to(y), self.z_max.to(y)
        inside = (z >= lo) & (z <= hi)
        return torch.where(inside, 3.0 * z.clamp_min(1e-12).log(), torch.full_like(z, math.inf))

    def clamp(self, y: torch.Tensor) -> torch.Tensor:
        """Poses y (B, 7) moved along their rays (t scaled) so that t_z lies in the range."""
        z = y[:, 2]
        target = torch.minimum(torch.maximum(z, self.z_min.to(y)), self.z_max.to(y))
        scale = torch.where(z > 0, target / torch.where(z > 0, z, torch.ones_like(z)), torch.ones_like(z))
        t = torch.where((z > 0)[:, None], y[:, :3] * scale[:, None], torch.stack(
            [torch.zeros_like(z), torch.zeros_like(z), target], -1))
        return torch.cat([t, y[:, 3:]], -1)


BOX_LOOSE = 2.0
"""A box may be up to this factor larger than the object's projection (a loose detection)."""
BOX_OCCLUDED = 4.0
"""… and up to this factor smaller (occlusion, truncation at the image border)."""


def box_depth_range(box_wh: torch.Tensor, K: torch.Tensor, extents: torch.Tensor) -> DepthRange:
    """The depths at which an object of bounding-box ``extents`` (B, 3) metres (its model frame) can
    project onto a box of ``box_wh`` (B, 2) px through K (B, 3, 3).

    With D the extents' diagonal (≥ the object's diameter) and b their middle value, the projection's
    largest side P at depth z satisfies f·(b/√2)/(z + D/2) ≤ P ≤ f·D/(z − D/2) (some edge of length ≥ b
    is at most 45° off the image plane), and P ∈ [s/BOX_LOOSE, BOX_OCCLUDED·s] for the box's largest side
    s. So z ≤ BOX_LOOSE·f·D/s + D/2 and z ≥ max(D/2, f·b/(√2·BOX_OCCLUDED·s) − D/2): in front of the
    camera, with the whole object at positive depth.
    """
    box_wh, K, extents = (torch.as_tensor(a, dtype=torch.float64) for a in (box_wh, K, extents))
    s = box_wh.amax(-1).clamp_min(1.0)
    f_lo = torch.minimum(K[:, 0, 0], K[:, 1, 1]).abs()
    f_hi = torch.maximum(K[:, 0, 0], K[:, 1, 1]).abs()
    diag = extents.norm(dim=-1)
    mid = extents.median(dim=-1).values
    z_max = BOX_LOOSE * f_hi * diag / s + 0.5 * diag
    z_min = torch.maximum(0.5 * diag, f_lo * mid / (math.sqrt(2.0) * BOX_OCCLUDED * s) - 0.5 * diag)
    return DepthRange(z_min, torch.maximum(z_max, 2.0 * z_min))


@dataclass(frozen=True, eq=False)
class PosteriorSamples:
    """Batched result of :func:`sample_posterior` (float64, input device). K samples, B RoIs.

    Attributes:
        y_mode: (B, 7) mode [t, q_wxyz].  T_mode: (B, 4, 4) mode ``T_cam_obj``.
        covariance: (B, 6, 6) Laplace covariance, GTSAM [ω, v] convention.
        cov_internal: (B, 6, 6) Laplace covariance over the solver's [δt, δθ].
        cost_mode: (B,) f at the mode.
        samples: (K, B, 7) AMIS samples [t, q_wxyz].
        cost: (K, B) f at the samples.
        log_weights: (K, B) normalised log importance weights (−inf for a non-finite sample).
        log_density: (K, B) log density w.r.t. Haar(π²) x Lebesgue (module docstring).
        log_normalizer: (B,) log Ẑ over R³ × S³.
        valid: (B,) bool.  reasons: B strings, '' where valid.
    """

    y_mode: torch.Tensor
    T_mode: torch.Tensor
    covariance: torch.Tensor
    cov_internal: torch.Tensor
    cost_mode: torch.Tensor
    samples: torch.Tensor
    cost: torch.Tensor
    log_weights: torch.Tensor
    log_density: torch.Tensor
    log_normalizer: torch.Tensor
    valid: torch.Tensor
    reasons: tuple[str, ...]


def corrected_weights(w2d: torch.Tensor, n_train_points: int | None) -> torch.Tensor:
    """w2d (B, N, 2) times √(N / n_train_points) (``docs/pnp.md``); unchanged when n_train_points is None."""
    if n_train_points is None:
        return w2d
    if isinstance(n_train_points, bool) or int(n_train_points) != n_train_points or n_train_points < 1:
        raise InputError(f"expected a positive integer or None, got {n_train_points!r}",
                         field="n_train_points")
    return w2d * math.sqrt(w2d.shape[1] / int(n_train_points))


def available_memory(device: torch.device) -> int:
    """Bytes that can still be allocated on ``device``: free GPU memory, or MemAvailable of the host."""
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 2**63 - 1  # unknown: do not refuse


def _check_sample_memory(num_samples, b: int, amis_opts: AMISOptions, device: torch.device) -> int:
    """``num_samples`` as an int; InputError when the samples of B RoIs cannot fit in memory.

    A low estimate per sample and RoI: the float64 pose [t, q] and its (4, 4) matrix, cost, weights,
    density and one proposal density per AMIS round.
    """
    if (
        isinstance(num_samples, bool)
        or not isinstance(num_samples, (int, float, np.integer, np.floating))
        or not float(num_samples).is_integer()
        or num_samples < 1
    ):
        raise InputError(f"expected a positive integer, got {num_samples!r}", field="num_samples")
    k = int(num_samples)
    need = k * b * 8 * (7 + 16 + 4 + 2 * amis_opts.num_iter)
    free = available_memory(device)
    if need > free:
        raise InputError(
            f"{k} samples x {b} RoI(s) need at least {need / 2**30:.1f} GiB, {free / 2**30:.1f} GiB "
            f"available on {device.type}; ask for fewer samples (or RoIs per call)",
            field="num_samples",
        )
    return k


def posterior_mode(
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    *,
    n_train_points: int | None = None,
    options: DistributionOptions = DistributionOptions(),
    bounds: Bounds | None = None,
    candidates: torch.Tensor | None = None,
) -> PnPSolution:
    """The mode that :func:`sample_posterior` starts from, on its own (e.g. to measure its depth first).

    Arguments as :func:`sample_posterior`; degenerate RoIs are flagged, not raised.
    """
    return _solve_mode(*_working_inputs(x3d, x2d, w2d, K, bounds, n_train_points), options, candidates)


def _solve_mode(x3d, x2d, w2d, K, bounds, options: DistributionOptions, candidates) -> PnPSolution:
    return solve_pnp(x3d, x2d, w2d, K, options=dataclasses.replace(options.solver, on_degenerate="flag"),
                     bounds=bounds, candidates=candidates)


def _working_inputs(x3d, x2d, w2d, K, bounds, n_train_points):
    """The inputs as solved and sampled: checked, at least float32, w2D corrected for N_train."""
    check_inputs(x3d, x2d, w2d, K)
    # Half-precision inputs (a mixed-precision network) are solved and sampled in float32 at least:
    # a float16 covariance or mode is too coarse to stay positive definite.
    work = torch.promote_types(x3d.dtype, torch.float32)
    x3d, x2d, w2d, K = (a.to(work) for a in (x3d, x2d, w2d, K))
    if bounds is not None:
        bounds = (bounds[0].to(work), bounds[1].to(work))
    return x3d, x2d, corrected_weights(w2d, n_train_points), K, bounds


def sample_posterior(
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    num_samples: int = 512,
    *,
    n_train_points: int | None = None,
    generator: torch.Generator | None = None,
    options: DistributionOptions = DistributionOptions(),
    bounds: Bounds | None = None,
    candidates: torch.Tensor | None = None,
    depth_prior: DepthPrior | None = None,
    depth_range: DepthRange | None = None,
) -> PosteriorSamples:
    """Mode, Laplace covariance and AMIS samples with densities for B RoIs at once (no gradient).

    x3d (B, N, 3) metres, object frame; x2d (B, N, 2) pixels; w2d (B, N, 2) >= 0; K (B, 3, 3).
    candidates: extra initial poses for the mode search (``solve_pnp``), (B, 4, 4) or (C, B, 4, 4).
    depth_prior: a measured depth per RoI (module docstring), or None.
    depth_range: the proper prior on depth (:class:`DepthRange`); None: the improper flat prior of
    EPro-PnP (kept for the layer's own tests; every estimator distribution has one).
    Invalid RoIs are flagged in ``valid``/``reasons``; their numbers are finite but meaningless.
    """
    x3d, x2d, w2d, K, bounds = _working_inputs(x3d, x2d, w2d, K, bounds, n_train_points)
    num_samples = _check_sample_memory(num_samples, x3d.shape[0], options.amis, x3d.device)
    counts = {
        "depth_prior": None if depth_prior is None else depth_prior.z.shape[0],
        "depth_range": None if depth_range is None else depth_range.z_min.shape[0],
    }
    for name, n in counts.items():
        if n is not None and n != x3d.shape[0]:
            raise InputError(f"expected one depth per RoI ({x3d.shape[0]}), got {n}", field=name)
    sol = _solve_mode(x3d, x2d, w2d, K, bounds, options, candidates)
    amis_opts = dataclasses.replace(options.amis, num_samples=int(num_samples))
    dt = options.solver.compute_dtype or x3d.dtype
    lm = options.solver.lm
    with torch.no_grad():
        x3d_c, x2d_c, w2d_c, K_c = (a.detach().to(dt) for a in (x3d, x2d, w2d, K))
        bounds_c = None if bounds is None else (bounds[0].detach().to(dt), bounds[1].detach().to(dt))
        delta = huber_delta(w2d_c, x2d_c, lm.relative_delta)

        def cost_fn(y: torch.Tensor) -> torch.Tensor:
            f = evaluate_cost(y, x3d_c, x2d_c, w2d_c, K_c, delta=delta, bounds=bounds_c, z_min=lm.z_min)
            if depth_prior is not None:
                f = f + depth_prior.cost(y)
            return f if depth_range is None else f + depth_range.cost(y)

        y_start, cov_start = sol.y.detach(), sol.cov_internal.detach()
        covariance, cost_mode = sol.covariance, sol.cost
        if depth_prior is not None:
            y_start, cov_start = depth_prior.start(y_start.double(), cov_start.double())
        if depth_range is not None:
            y_start = depth_range.clamp(y_start.double())
        if depth_prior is not None or depth_range is not None:
            covariance = internal_to_gtsam_covariance(cov_start.double(), y_start.double())
            cost_mode = cost_fn(y_start.to(dt)[None])[0]
        res = amis(cost_fn, y_start, cov_start, amis_opts, generator, cost_dtype=dt)
        cost = res.cost.double()
        log_v = -cost - res.log_q_mix
        finite = torch.isfinite(log_v)
        log_v = torch.where(finite, log_v, torch.full_like(log_v, -math.inf))
        has_weight = finite.any(0)
        log_v_safe = torch.where(has_weight[None], log_v, torch.zeros_like(log_v))
        log_z = torch.logsumexp(log_v_safe, 0) - math.log(log_v.shape[0])
        log_weights = torch.log_softmax(log_v_safe, 0)
        log_weights = torch.where(finite, log_weights, torch.full_like(log_weights, -math.inf))
        log_density = torch.where(finite, -cost - log_z + LOG_2, torch.full_like(cost, -math.inf))
        y_mode = y_start.double()
        y_mode = torch.cat([y_mode[:, :3], torch.nn.functional.normalize(y_mode[:, 3:], dim=-1)], -1)
    reasons = tuple(
        r or ("" if bool(has_weight[b]) else "AMIS produced no finite importance weight")
        for b, r in enumerate(sol.reasons)
    )
    return PosteriorSamples(
        y_mode=y_mode,
        T_mode=yvec_to_matrix(y_mode),
        covariance=covariance.double(),
        cov_internal=cov_start.double(),
        cost_mode=cost_mode.double(),
        samples=res.samples,
        cost=cost,
        log_weights=log_weights,
        log_density=log_density,
        log_normalizer=log_z,
        valid=torch.tensor([not r for r in reasons], device=x3d.device),
        reasons=reasons,
    )


def _per_roi(name: str, value, b: int, default, shape: tuple[int, ...]) -> np.ndarray:
    if value is None:
        return np.broadcast_to(np.asarray(default, dtype=np.float64), (b, *shape))
    arr = np.asarray(value.detach().cpu() if isinstance(value, torch.Tensor) else value, dtype=np.float64)
    if arr.shape != (b, *shape):
        raise InputError(f"expected shape {(b, *shape)} (one per RoI), got {arr.shape}", field=name)
    return arr


def pose_distribution(
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    num_samples: int = 512,
    *,
    obj_ids: Sequence[int] | np.ndarray | torch.Tensor | None = None,
    scores: Sequence[float] | np.ndarray | torch.Tensor | None = None,
    bboxes: np.ndarray | torch.Tensor | None = None,
    n_train_points: int | None = None,
    generator: torch.Generator | None = None,
    options: DistributionOptions | None = None,
    bounds: Bounds | None = None,
    candidates: torch.Tensor | None = None,
    depth_prior: DepthPrior | None = None,
    depth_range: DepthRange | None = None,
) -> list[PoseDistribution | None]:
    """One :class:`PoseDistribution` of ``T_cam_obj`` per RoI.

    Args:
        x3d: (B, N, 3) object coordinates, metres.  x2d: (B, N, 2) pixels.  w2d: (B, N, 2) >= 0.
        K: (B, 3, 3) pinhole intrinsics.
        num_samples: K, AMIS samples per RoI (split over ``options.amis.num_iter`` rounds).
        obj_ids: (B,) BOP ids (default 0).  scores: (B,) in [0, 1] (default 1).
        bboxes: (B, 4) ``x, y, w, h`` pixels of the crops (default: the box around x2d).
        n_train_points: number of points w2D was normalised over in training (``docs/pnp.md``), or None.
        generator: torch.Generator (on the input device) for reproducible samples.
        options: :class:`DistributionOptions`.
        bounds: ``(lb, ub)`` (B, 2) each, projection clamp (None at test time, as EPro-PnP).
        candidates: extra initial ``T_cam_obj`` (B, 4, 4) or (C, B, 4, 4) competing on cost with EPnP
            (e.g. a pose from filtered correspondences, or a network's direct pose).
        depth_prior: a measured depth per RoI (:class:`DepthPrior`, module docstring), or None.
        depth_range: the proper prior on depth per RoI (:class:`DepthRange`, module docstring), or None.

    Returns:
        B distributions; ``None`` for an invalid RoI only with ``options.on_invalid == "none"``.
    """
    options = options or DistributionOptions()
    check_inputs(x3d, x2d, w2d, K)
    b = x3d.shape[0]
    obj = _per_roi("obj_ids", obj_ids, b, 0, ())
    if not np.all(obj == np.round(obj)):
        raise InputError("expected integer object ids", field="obj_ids")
    score = _per_roi("scores", scores, b, 1.0, ())
    if not np.all((score >= 0) & (score <= 1)):
        raise InputError("expected scores in [0, 1]", field="scores")
    if bboxes is None:
        lo = x2d.detach().amin(1).double().cpu().numpy()
        hi = x2d.detach().amax(1).double().cpu().numpy()
        box = np.concatenate([lo, hi - lo], axis=-1)
    else:
        box = _per_roi("bboxes", bboxes, b, 0.0, (4,))
    post = sample_posterior(x3d, x2d, w2d, K, num_samples, n_train_points=n_train_points,
                            generator=generator, options=options, bounds=bounds, candidates=candidates,
                            depth_prior=depth_prior, depth_range=depth_range)
    bad = [f"RoI {i}: {r}" for i, r in enumerate(post.reasons) if r]
    if bad and options.on_invalid == "raise":
        raise InputError("degenerate PnP problem: " + "; ".join(bad), field="x3d/x2d/w2d")
    samples = yvec_to_matrix(post.samples).transpose(0, 1).cpu().numpy()  # (B, K, 4, 4)
    mode = post.T_mode.cpu().numpy()
    cov = post.covariance.cpu().numpy()
    logw = post.log_weights.T.cpu().numpy()
    logd = post.log_density.T.cpu().numpy()
    cost_mode = post.cost_mode.cpu().numpy()
    out: list[PoseDistribution | None] = []
    for i in range(b):
        if post.reasons[i]:
            out.append(None)
            continue
        try:
            dist = PoseDistribution(
                obj_id=int(obj[i]), score=float(score[i]), bbox=box[i], mode=mode[i], covariance=cov[i],
                samples=samples[i], log_weights=logw[i], log_density=logd[i],
                cost_at_mode=float(cost_mode[i]),
            )
        except InputError as e:
            # The solver found a mode, but its numbers do not make a distribution (e.g. a covariance
            # that is not positive definite at an extreme focal length): that RoI alone is invalid.
            if options.on_invalid == "raise":
                raise InputError(f"degenerate PnP problem: RoI {i}: {e}", field="x3d/x2d/w2d") from None
            dist = None
        out.append(dist)
    return out


def log_density_at(
    T_cam_obj: torch.Tensor,
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    log_normalizer: torch.Tensor,
    *,
    n_train_points: int | None = None,
    relative_delta: float = 0.1,
    z_min: float = 0.01,
    bounds: Bounds | None = None,
    depth_range: DepthRange | None = None,
) -> torch.Tensor:
    """log p(T) = −f(T) − log Ẑ + log 2 w.r.t. Haar(π²) x Lebesgue, at arbitrary poses (float64).

    T_cam_obj: (M, B, 4, 4) or (B, 4, 4); log_normalizer: (B,) (``PosteriorSamples.log_normalizer``).
    Returns (M, B) or (B,). The same ``n_train_points``, cost settings and ``depth_range`` as for
    sampling must be used (−inf outside the range).
    """
    _check_finite_poses(T_cam_obj, "T_cam_obj")
    w = corrected_weights(w2d, n_train_points).detach().double()
    x3d_d, x2d_d, K_d = (a.detach().double() for a in (x3d, x2d, K))
    with torch.no_grad():
        delta = huber_delta(w, x2d_d, relative_delta)
        y = matrix_to_yvec(T_cam_obj.detach().double())
        b_d = None if bounds is None else (bounds[0].double(), bounds[1].double())
        f = evaluate_cost(y, x3d_d, x2d_d, w, K_d, delta=delta, bounds=b_d, z_min=z_min)
        if depth_range is not None:
            f = f + depth_range.cost(y)
        return -f - log_normalizer.double() + LOG_2


def _check_finite_poses(T: torch.Tensor, field: str) -> None:
    """Raise ``InputError(field=field)`` where T (..., B, 4, 4) has a non-finite entry (it would give a
    NaN density)."""
    bad = ~torch.isfinite(T.detach()).all(dim=-1).all(dim=-1)
    if bool(bad.any()):
        raise InputError(f"contains NaN or inf (first at index {tuple(bad.nonzero()[0].tolist())})",
                         field=field)


def hdr_level(dist: PoseDistribution, log_density_true: float) -> float:
    """Smallest α whose α-highest-density region contains a pose of density ``log_density_true``.

    Estimated from the weighted samples: Σ_j w_j [log_density_j ≥ log_density_true]. The pose is inside the
    α-HDR iff the result is ≤ α. The Monte-Carlo error is about √(α(1−α)/ESS).
    """
    inside = dist.log_density >= float(log_density_true)
    return float(np.sum(dist.weights[inside]))


def hdr_levels(
    dists: Sequence[PoseDistribution],
    T_true: torch.Tensor | np.ndarray,
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    *,
    n_train_points: int | None = None,
    options: DistributionOptions | None = None,
    depth_range: DepthRange | None = None,
) -> np.ndarray:
    """HDR levels (B,) of the true poses T_true (B, 4, 4) under the distributions of the same B RoIs
    (sampled with the same ``depth_range``; a true pose outside it has level 1).

    The density at T_true is evaluated from the correspondences (the same ones and the same
    ``n_train_points`` as given to :func:`pose_distribution`). log Ẑ is not stored in a distribution; it
    cancels: log p(T_true) = log_density_j + f(sample_j) − f(T_true) for the highest-weight sample j.
    """
    options = options or DistributionOptions()
    b = x3d.shape[0]
    if len(dists) != b:
        raise InputError(f"expected {b} distributions (one per RoI), got {len(dists)}", field="dists")
    missing = [i for i, d in enumerate(dists) if d is None]
    if missing:
        raise InputError(f"no distribution for RoIs {missing} (invalid RoIs); drop them first", field="dists")
    # A tensor is detached and moved as is (np.asarray fails on CUDA tensors and on ones with grad).
    if isinstance(T_true, torch.Tensor):
        T_true = T_true.detach().to(dtype=torch.float64, device=x3d.device)
    else:
        T_true = torch.as_tensor(np.asarray(T_true), dtype=torch.float64, device=x3d.device)
    if T_true.shape != (b, 4, 4):
        raise InputError(f"expected shape ({b}, 4, 4), got {tuple(T_true.shape)}", field="T_true")
    # A NaN pose would compare False with every sample density and report level 0 ("inside every HDR").
    _check_finite_poses(T_true, "T_true")
    ref = [int(np.argmax(d.log_weights)) for d in dists]
    T_ref = torch.as_tensor(np.stack([d.samples[j] for d, j in zip(dists, ref, strict=True)]),
                            dtype=torch.float64, device=x3d.device)
    lm = options.solver.lm
    zero = torch.zeros(b, dtype=torch.float64, device=x3d.device)
    # With log Ẑ = 0 this is −f + log 2 at both poses: the difference is exact.
    rel = log_density_at(torch.stack([T_true, T_ref]), x3d, x2d, w2d, K, zero, n_train_points=n_train_points,
                         relative_delta=lm.relative_delta, z_min=lm.z_min,
                         depth_range=depth_range).cpu().numpy()
    out = np.empty(b)
    for i, (d, j) in enumerate(zip(dists, ref, strict=True)):
        out[i] = hdr_level(d, d.log_density[j] + rel[0, i] - rel[1, i]) if np.isfinite(rel[0, i]) else 1.0
    return out
