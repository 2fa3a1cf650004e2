"""Solver tests: LM / Gauss-Newton recover exact poses from noise-free data, RSLM and EPnP
initialisation, candidate selection, the differentiable GN step, and solve_pnp on noisy data."""

from __future__ import annotations

import math

import numpy as np
import torch

from eprogdr.pnp import LMOptions, SolverOptions, gauss_newton, levenberg_marquardt, solve_pnp
from eprogdr.pnp.cost import evaluate_cost, huber_delta
from eprogdr.pnp.initialization import epnp_init, rslm_init, select_lowest_cost, top_weight_indices
from eprogdr.pnp.pose_vector import apply_increment, matrix_to_yvec, yvec_to_matrix
from eprogdr.pnp.synthetic import make_problems

F64 = torch.float64


def _pose_error(T_est, T_true):
    return (T_est - T_true).abs().amax(dim=(-2, -1))


def _random_starts(y, max_angle, seed):
    """Starts up to ``max_angle`` rad of rotation error (random axes) and 10 % translation error."""
    g = torch.Generator().manual_seed(seed)
    B = y.shape[0]
    axis = torch.randn(B, 3, generator=g, dtype=F64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = max_angle * torch.rand(B, 1, generator=g, dtype=F64)
    dt = 0.1 * y[:, 2:3] * torch.randn(B, 3, generator=g, dtype=F64)
    return apply_increment(y, torch.cat([dt, axis * torch.tan(angle / 2)], dim=-1))


def test_lm_recovers_exact_pose_from_random_starts():
    p = make_problems(32, 60, seed=11)
    y_true = matrix_to_yvec(p.T_cam_obj)
    y0 = _random_starts(y_true, max_angle=1.4, seed=2)  # up to 80 degrees off
    res = levenberg_marquardt(y0, p.x3d, p.x2d_clean, p.w2d, p.K, LMOptions(num_iter=40))
    assert bool(res.valid.all())
    assert float(_pose_error(yvec_to_matrix(res.y), p.T_cam_obj).max()) < 1e-10
    assert float(res.cost.max()) < 1e-16
    # The trust region never accepts an increase.
    delta = huber_delta(p.w2d, p.x2d_clean)
    c0 = evaluate_cost(y0, p.x3d, p.x2d_clean, p.w2d, p.K, delta=delta)
    res3 = levenberg_marquardt(y0, p.x3d, p.x2d_clean, p.w2d, p.K, LMOptions(num_iter=3))
    assert bool((res3.cost <= c0).all())


def test_gauss_newton_from_epnp_recovers_exact_pose():
    p = make_problems(16, 200, seed=12)
    y0, ok, reasons = epnp_init(p.x3d, p.x2d_clean, p.w2d, p.K)
    assert bool(ok.all()) and reasons == ("",) * 16
    res = gauss_newton(y0, p.x3d, p.x2d_clean, p.w2d, p.K, LMOptions(num_iter=3))
    assert float(_pose_error(yvec_to_matrix(res.y), p.T_cam_obj).max()) < 1e-10


def test_rslm_alone_recovers_exact_pose():
    p = make_problems(16, 80, seed=13)
    sol = solve_pnp(
        p.x3d,
        p.x2d_clean,
        p.w2d,
        p.K,
        use_epnp=False,
        rslm_proposals=32,
        compute_dtype=None,
        lm=LMOptions(num_iter=20),
    )
    assert all(sol.valid.tolist())
    assert float(_pose_error(sol.T_cam_obj, p.T_cam_obj).max()) < 1e-10


def test_rslm_proposals_and_lowest_cost_selection():
    p = make_problems(4, 50, seed=14)
    delta = huber_delta(p.w2d, p.x2d)
    gen = torch.Generator().manual_seed(0)
    props = rslm_init(p.x3d, p.x2d, p.w2d, p.K, delta=delta, num_proposals=6, generator=gen)
    assert props.shape == (6, 4, 7)
    true = matrix_to_yvec(p.T_cam_obj)
    bad = true.clone()
    bad[:, 2] += 0.3
    cands = torch.stack([bad, true, torch.full_like(true, math.nan)])
    best, cost = select_lowest_cost(cands, p.x3d, p.x2d, p.w2d, p.K, delta=delta)
    assert torch.equal(best, true)
    assert torch.allclose(cost, evaluate_cost(true, p.x3d, p.x2d, p.w2d, p.K, delta=delta))


def test_top_weight_indices():
    w = torch.arange(20, dtype=F64).view(1, 20, 1).expand(1, 20, 2)
    idx = top_weight_indices(w, 0.2, 6)
    assert sorted(idx[0].tolist()) == list(range(14, 20))


def test_extra_candidate_is_used():
    """A given candidate (e.g. the network's direct pose) competes with EPnP on cost."""
    p = make_problems(4, 40, seed=15)
    sol = solve_pnp(
        p.x3d,
        p.x2d_clean,
        p.w2d,
        p.K,
        use_epnp=False,
        candidates=p.T_cam_obj,
        compute_dtype=None,
        lm=LMOptions(num_iter=2),
    )
    assert float(_pose_error(sol.T_cam_obj, p.T_cam_obj).max()) < 1e-12
    wrong = p.T_cam_obj.clone()
    wrong[:, 2, 3] += 0.5
    sol = solve_pnp(
        p.x3d, p.x2d_clean, p.w2d, p.K, candidates=torch.stack([wrong, wrong]), compute_dtype=None
    )
    assert float(_pose_error(sol.T_cam_obj, p.T_cam_obj).max()) < 1e-9


def test_solve_pnp_noisy_default_float32():
    p = make_problems(16, 512, seed=16)
    x3d, x2d, w2d, K = (a.float() for a in (p.x3d, p.x2d, p.w2d, p.K))
    sol = solve_pnp(x3d, x2d, w2d, K)
    assert sol.T_cam_obj.dtype == torch.float32 and sol.covariance.shape == (16, 6, 6)
    assert all(sol.valid.tolist()) and sol.reasons == ("",) * 16
    t_err = (sol.T_cam_obj[:, :3, 3].double() - p.T_cam_obj[:, :3, 3]).norm(dim=-1)
    # 10 cm object at 0.3-1.5 m with 1 px noise and 512 points: the error is a few mm at most.
    assert float(t_err.max()) < 0.01
    assert bool((torch.linalg.eigvalsh(sol.covariance.double()) > 0).all())
    # The mode is at least as good (in cost) as EPnP's initialisation.
    delta = huber_delta(w2d, x2d)
    y_epnp, _, _ = epnp_init(x3d, x2d, w2d, K)
    c_epnp = evaluate_cost(y_epnp, x3d, x2d, w2d, K, delta=delta)
    assert bool((sol.cost <= c_epnp * (1 + 1e-5)).all())


def test_trust_region_lm_option_and_options_override():
    p = make_problems(8, 128, seed=17)
    sol_gn = solve_pnp(p.x3d, p.x2d, p.w2d, p.K, compute_dtype=None)
    opts = SolverOptions(compute_dtype=None, lm=LMOptions(num_iter=30))
    sol_lm = solve_pnp(p.x3d, p.x2d, p.w2d, p.K, options=opts)
    # Same minimum on well-posed problems; the trust region (30 iterations) is at least as low as
    # 3 Gauss-Newton steps, which stop within a tiny fraction of the noise level (~1e-5 relative).
    assert float(_pose_error(sol_gn.T_cam_obj, sol_lm.T_cam_obj).max()) < 1e-3
    assert bool((sol_lm.cost <= sol_gn.cost + 1e-9).all())
    assert torch.allclose(sol_gn.cost, sol_lm.cost, rtol=1e-4)


def test_differentiable_gauss_newton_step():
    p = make_problems(3, 40, seed=18)
    x2d = p.x2d.clone().requires_grad_(True)
    w2d = p.w2d.clone().requires_grad_(True)
    y0, _, _ = epnp_init(p.x3d, p.x2d, p.w2d, p.K)
    res = levenberg_marquardt(y0, p.x3d, x2d, w2d, p.K, LMOptions(num_iter=40))
    assert not res.y.requires_grad and res.y_plus.requires_grad
    # At the converged mode the extra step is (numerically) zero, but it carries gradients.
    assert float((res.y_plus.detach() - res.y).abs().max()) < 1e-9
    gx, gw = torch.autograd.grad(res.y_plus[:, :3].sum(), (x2d, w2d))
    assert bool(torch.isfinite(gx).all()) and float(gx.abs().max()) > 0
    assert bool(torch.isfinite(gw).all())
    # Moving all image points right moves the translation right: d t_x / d x2d_u > 0 in sum.
    assert float(gx[..., 0].sum()) > 0


def test_a_failed_epnp_is_recorded_with_its_reason(monkeypatch):
    import cv2

    import eprogdr.pnp.initialization as init

    p = make_problems(4, 64, seed=31)
    real = cv2.solvePnP
    calls = iter(range(100))

    def flaky(*args, **kwargs):
        i = next(calls)
        if i == 1:
            raise cv2.error("simulated failure")
        if i == 2:
            return False, np.zeros((3, 1)), np.zeros((3, 1))
        return real(*args, **kwargs)

    monkeypatch.setattr(init.cv2, "solvePnP", flaky)
    sol = solve_pnp(p.x3d, p.x2d, p.w2d, p.K)
    assert sol.init_notes[0] == sol.init_notes[3] == ""
    assert sol.init_notes[1].startswith("OpenCV EPnP raised: ") and "simulated failure" in sol.init_notes[1]
    assert sol.init_notes[2].startswith("OpenCV EPnP reported no solution; started from the centre")
