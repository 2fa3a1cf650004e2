"""``solve_pnp``: the checked, batched PnP entry point returning the mode pose, its Laplace covariance
in GTSAM's convention and the cost, per RoI.

Pipeline: validate → candidates (OpenCV EPnP on the top fraction of points by weight, optional RSLM
proposals, optional caller candidates such as a network's direct pose) → lowest-cost candidate →
Gauss-Newton / Levenberg-Marquardt on all points → covariance conversion.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import torch

from eprogdr.errors import InputError
from eprogdr.pnp.camera import Bounds
from eprogdr.pnp.cost import huber_delta
from eprogdr.pnp.covariance import internal_to_gtsam_covariance
from eprogdr.pnp.initialization import center_translation, epnp_init, rslm_init, select_lowest_cost
from eprogdr.pnp.levenberg_marquardt import LMOptions, levenberg_marquardt
from eprogdr.pnp.pose_vector import matrix_to_yvec, yvec_to_matrix
from eprogdr.pnp.validation import check_bounds, check_inputs, degenerate_reasons, solution_reasons

_FAST_GN = LMOptions(num_iter=3, fast_mode=True, compute_gn_step=False)


@dataclass(frozen=True)
class SolverOptions:
    """Settings of ``solve_pnp``.

    Default: EPnP on the top 20 % of points by mean weight, then 3 Gauss-Newton steps on all points
    in float32 (EPro-PnP's inference setting). ``rslm_proposals > 0`` adds RSLM
    proposals (EPro-PnP v2 (Chen et al., arXiv:2303.12787, 2023) uses 128 × 8 points × 5 LM iterations).
    ``lm`` sets the refinement; use
    ``LMOptions(num_iter=10)`` for the trust-region LM. ``compute_dtype=None`` solves in the input
    dtype. ``on_degenerate="raise"`` raises ``InputError`` instead of flagging RoIs.
    """

    use_epnp: bool = True
    epnp_fraction: float = 0.2
    epnp_min_points: int = 6
    rslm_proposals: int = 0
    rslm_points: int = 8
    rslm_iter: int = 5
    lm: LMOptions = _FAST_GN
    compute_dtype: torch.dtype | None = torch.float32
    on_degenerate: Literal["flag", "raise"] = "flag"
    seed: int = 0


@dataclass(frozen=True)
class PnPSolution:
    """Result of ``solve_pnp`` (input dtype and device).

    T_cam_obj (B, 4, 4) the mode; covariance (B, 6, 6) Laplace covariance in GTSAM's Pose3 tangent
    [ω, v] (right perturbation); cost (B,) f at the mode; valid (B,) bool; reasons: B strings, ''
    where valid; y (B, 7) = [t, q_wxyz]; cov_internal (B, 6, 6) over the solver's [δt, δθ].
    Rows with valid False hold finite values that must not be used as poses. init_notes: B strings,
    '' where the initialisation went as asked, else what fell back (a failed EPnP, with OpenCV's
    reason, or a non-finite initial pose replaced by the centre-based translation).
    """

    T_cam_obj: torch.Tensor
    covariance: torch.Tensor
    cost: torch.Tensor
    valid: torch.Tensor
    reasons: tuple[str, ...]
    y: torch.Tensor
    cov_internal: torch.Tensor
    init_notes: tuple[str, ...] = ()


def solve_pnp(
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    w2d: torch.Tensor,
    K: torch.Tensor,
    *,
    options: SolverOptions | None = None,
    candidates: torch.Tensor | None = None,
    bounds: Bounds | None = None,
    **overrides,
) -> PnPSolution:
    """Batched PnP: the mode T_cam_obj, its GTSAM covariance and cost per RoI.

    x3d (B, N, 3) metres in the object frame; x2d (B, N, 2) pixels; w2d (B, N, 2) >= 0; K (B, 3, 3).
    candidates: extra initial T_cam_obj, (B, 4, 4) or (C, B, 4, 4) (e.g. a network's direct pose),
    competing on cost with EPnP/RSLM. bounds: ``(lb, ub)`` (B, 2) each, clamps projections.
    ``overrides`` are ``SolverOptions`` fields, e.g. ``solve_pnp(..., rslm_proposals=128)``.
    Not differentiable (use ``levenberg_marquardt`` for the training path).
    """
    options = dataclasses.replace(options or SolverOptions(), **overrides)
    check_inputs(x3d, x2d, w2d, K)
    check_bounds(bounds, x3d)
    if candidates is not None:
        candidates = _check_candidates(candidates, x3d)
    pre = degenerate_reasons(x3d, x2d, w2d)
    out_dtype = x3d.dtype
    dt = options.compute_dtype or out_dtype
    with torch.no_grad():
        x3d_c, x2d_c, w2d_c, K_c = (a.detach().to(dt) for a in (x3d, x2d, w2d, K))
        bounds_c = None if bounds is None else (bounds[0].detach().to(dt), bounds[1].detach().to(dt))
        delta = huber_delta(w2d_c, x2d_c, options.lm.relative_delta)
        cands = []
        notes = [""] * x3d.shape[0]
        if options.use_epnp:
            y_epnp, _, epnp_reasons = epnp_init(
                x3d_c, x2d_c, w2d_c, K_c, fraction=options.epnp_fraction, min_points=options.epnp_min_points
            )
            others = options.rslm_proposals > 0 or candidates is not None
            fallback = "the other initial candidates competed" if others else (
                "started from the centre-based translation, identity rotation"
            )
            notes = [f"{r}; {fallback}" if r else "" for r in epnp_reasons]
            cands.append(y_epnp[None])
        if options.rslm_proposals > 0:
            gen = torch.Generator(device=x3d.device).manual_seed(options.seed)
            cands.append(rslm_init(
                x3d_c, x2d_c, w2d_c, K_c, delta=delta, num_proposals=options.rslm_proposals,
                num_points=options.rslm_points, num_iter=options.rslm_iter, lm=options.lm,
                bounds=bounds_c, generator=gen,
            ))
        if candidates is not None:
            cands.append(matrix_to_yvec(candidates.detach().to(dt)))
        if not cands:
            raise InputError("no initialisation: enable use_epnp or rslm_proposals, or pass candidates",
                             field="options")
        all_cands = torch.cat(cands, dim=0)
        if all_cands.shape[0] == 1:
            y0 = all_cands[0]
        else:
            y0, _ = select_lowest_cost(all_cands, x3d_c, x2d_c, w2d_c, K_c, delta=delta, bounds=bounds_c,
                                       z_min=options.lm.z_min)
        for b in torch.nonzero(~torch.isfinite(y0).all(dim=-1)).flatten().tolist():
            notes[b] = "; ".join(filter(None, [notes[b], "non-finite initial pose: started from the centre"]))
        y0 = _finite_or_center(y0, x3d_c, x2d_c, w2d_c, K_c)
        res = levenberg_marquardt(y0, x3d_c, x2d_c, w2d_c, K_c, options.lm, delta=delta, bounds=bounds_c)
        y = _finite_or_center(res.y, x3d_c, x2d_c, w2d_c, K_c)
        post = solution_reasons(y, x3d_c, w2d_c, res.valid, options.lm.z_min)
        reasons = tuple(a or b for a, b in zip(pre, post, strict=True))
        valid = torch.tensor([not r for r in reasons], device=x3d.device)
        cov_gtsam = internal_to_gtsam_covariance(res.cov_internal, y)
        cost = torch.where(torch.isfinite(res.cost), res.cost, torch.full_like(res.cost, torch.finfo(dt).max))
    if options.on_degenerate == "raise" and not bool(valid.all()):
        bad = [f"RoI {b}: {r}" for b, r in enumerate(reasons) if r]
        raise InputError("degenerate PnP problem: " + "; ".join(bad), field="x3d/x2d/w2d")
    return PnPSolution(
        T_cam_obj=yvec_to_matrix(y).to(out_dtype),
        covariance=cov_gtsam.to(out_dtype),
        cost=cost.to(out_dtype),
        valid=valid,
        reasons=reasons,
        y=y.to(out_dtype),
        cov_internal=res.cov_internal.to(out_dtype),
        init_notes=tuple(notes),
    )


def _check_candidates(candidates: torch.Tensor, x3d: torch.Tensor) -> torch.Tensor:
    B = x3d.shape[0]
    if candidates.dim() == 3:
        candidates = candidates[None]
    if candidates.dim() != 4 or tuple(candidates.shape[1:]) != (B, 4, 4):
        raise InputError(f"expected T_cam_obj of shape (B, 4, 4) or (C, B, 4, 4) with B = {B}, "
                         f"got {tuple(candidates.shape)}", field="candidates")
    if not bool(torch.isfinite(candidates).all()):
        raise InputError("contains NaN or inf", field="candidates")
    return candidates


def _finite_or_center(y, x3d, x2d, w2d, K) -> torch.Tensor:
    """Replace non-finite rows of y (B, 7) by the centre-based translation and identity rotation."""
    finite = torch.isfinite(y).all(dim=-1, keepdim=True)
    if bool(finite.all()):
        return y
    t = center_translation(x3d, x2d, w2d, K)
    t = torch.where(torch.isfinite(t), t, torch.tensor([0.0, 0.0, 1.0], dtype=y.dtype, device=y.device))
    q = torch.zeros_like(y[:, 3:])
    q[:, 0] = 1.0
    return torch.where(finite, y, torch.cat([t, q], dim=-1))
