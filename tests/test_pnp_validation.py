"""Degenerate and bad input: each case gives an InputError naming the argument, or a flagged RoI
(valid False, a reason), and never a silent NaN."""

from __future__ import annotations

import math

import pytest
import torch

from eprogdr.errors import InputError
from eprogdr.pnp import LMOptions, PnPSolution, solve_pnp
from eprogdr.pnp.synthetic import make_problems

F64 = torch.float64


def _base(B=3, N=40, seed=0):
    p = make_problems(B, N, seed=seed)
    return p, [p.x3d.clone(), p.x2d.clone(), p.w2d.clone(), p.K.clone()]


def _all_finite(sol: PnPSolution) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in (sol.T_cam_obj, sol.covariance, sol.cost, sol.y))


def _flagged(args, b, needle, **kw):
    sol = solve_pnp(*args, **kw)
    assert _all_finite(sol)
    assert not bool(sol.valid[b]), sol.reasons
    assert needle in sol.reasons[b], sol.reasons[b]
    others = [i for i in range(len(sol.reasons)) if i != b]
    assert all(bool(sol.valid[i]) for i in others), sol.reasons
    return sol


def test_all_weights_zero_is_flagged():
    _, args = _base()
    args[2][1] = 0.0
    _flagged(args, 1, "all weights are zero")


def test_fewer_than_four_points():
    _, args = _base(N=3)
    with pytest.raises(InputError, match="at least 4 points") as e:
        solve_pnp(*args)
    assert e.value.field == "x3d"
    _, args = _base()
    args[2][2, 3:] = 0.0  # only 3 points keep a weight
    _flagged(args, 2, "fewer than 4 points with positive weight (3)")


def test_collinear_3d_points_are_flagged():
    p, args = _base()
    s = torch.linspace(-0.05, 0.05, 40, dtype=F64)[:, None]
    line = s * torch.tensor([[1.0, 2.0, -1.0]], dtype=F64)
    args[0][0] = line
    T = p.T_cam_obj[0]
    xc = line @ T[:3, :3].T + T[:3, 3]
    args[1][0] = (xc @ p.K[0].T)[:, :2] / xc[:, 2:]
    _flagged(args, 0, "3D points are collinear")


def test_coplanar_with_camera_centre_is_flagged():
    """Points on a plane through the camera centre project to a line: depth along it is unobservable."""
    p, args = _base()
    g = torch.Generator().manual_seed(0)
    ab = torch.rand(40, 2, generator=g, dtype=F64) - 0.5
    # Plane spanned by the optical axis and the x axis, 1 m ahead: y_cam = 0.
    pts_cam = torch.stack([0.1 * ab[:, 0], torch.zeros(40, dtype=F64), 1.0 + 0.1 * ab[:, 1]], dim=-1)
    args[0][1] = pts_cam  # object frame = camera frame (identity pose)
    args[1][1] = (pts_cam @ p.K[1].T)[:, :2] / pts_cam[:, 2:]
    _flagged(args, 1, "2D points are collinear")


def test_points_at_infinity_are_flagged():
    p, args = _base()
    T = p.T_cam_obj[2].clone()
    T[:3, 3] = torch.tensor([0.0, 0.0, 1e7], dtype=F64)
    xc = args[0][2] @ T[:3, :3].T + T[:3, 3]
    args[1][2] = (xc @ p.K[2].T)[:, :2] / xc[:, 2:]
    _flagged(args, 2, "single spot")


def test_points_behind_the_camera_are_flagged():
    """A start behind the camera: every point is z-clipped, LM has no gradient and cannot leave.
    The result is flagged instead of returned as a pose."""
    p, args = _base()
    behind = p.T_cam_obj.clone()
    behind[0, 2, 3] = -1.0
    sol = _flagged(args, 0, "behind the camera", use_epnp=False, candidates=behind, lm=LMOptions(num_iter=5))
    assert float(sol.T_cam_obj[0, 2, 3]) < 0


@pytest.mark.parametrize("name", ["x3d", "x2d", "w2d", "K"])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_nan_or_inf_in_any_input_raises(name, bad):
    _, args = _base()
    i = ["x3d", "x2d", "w2d", "K"].index(name)
    args[i][1].view(-1)[0] = bad
    with pytest.raises(InputError, match=r"NaN or inf \(first in RoI 1\)") as e:
        solve_pnp(*args)
    assert e.value.field == name


def test_singular_or_invalid_intrinsics_raise():
    _, args = _base()
    args[3][2, 0, 0] = 0.0
    with pytest.raises(InputError, match="singular or invalid intrinsics in RoI 2") as e:
        solve_pnp(*args)
    assert e.value.field == "K"
    _, args = _base()
    args[3][0] = 0.0
    with pytest.raises(InputError, match="bottom row must be"):
        solve_pnp(*args)


def test_negative_weights_and_shape_mismatch_raise():
    _, args = _base()
    args[2][0, 0, 0] = -1.0
    with pytest.raises(InputError, match="weights must be >= 0") as e:
        solve_pnp(*args)
    assert e.value.field == "w2d"
    _, args = _base()
    args[1] = args[1][:, :-1]
    with pytest.raises(InputError, match=r"expected shape \(3, 40, 2\)") as e:
        solve_pnp(*args)
    assert e.value.field == "x2d"
    _, args = _base()
    with pytest.raises(InputError, match="candidates"):
        solve_pnp(*args, candidates=torch.eye(4, dtype=F64))


def test_on_degenerate_raise():
    _, args = _base()
    args[2][1] = 0.0
    with pytest.raises(InputError, match="RoI 1: all weights are zero"):
        solve_pnp(*args, on_degenerate="raise")


def test_bad_bounds_raise_naming_bounds():
    """NaN bounds used to surface as a misleading 'non-finite pose' flag; wrong shapes broadcast."""
    _, args = _base()
    lb = torch.full((3, 2), -100.0, dtype=F64)
    ub = torch.full((3, 2), 800.0, dtype=F64)
    assert all(solve_pnp(*args, bounds=(lb, ub)).valid.tolist())
    nan_lb = lb.clone()
    nan_lb[1, 0] = math.nan
    cases = [
        ((nan_lb, ub), r"lb: contains NaN or inf \(first in RoI 1\)"),
        ((lb[:1], ub), r"lb: expected shape \(3, 2\), got \(1, 2\)"),
        ((ub, lb), r"expected lb < ub on both axes \(not in RoI 0\)"),
        ((lb,), "pair"),
    ]
    for bounds, msg in cases:
        with pytest.raises(InputError, match=msg) as e:
            solve_pnp(*args, bounds=bounds)
        assert e.value.field == "bounds"


@pytest.mark.parametrize(
    ("row", "value", "pnp_message"),
    [((1, 0), 3.0, "singular or invalid intrinsics in RoI 1"), ((2, 1), 0.1, "bottom row must be")],
)
def test_pnp_and_the_input_loaders_share_the_structural_intrinsics_rule(row, value, pnp_message):
    """PnP applies the structural part of the one intrinsics rule (eprogdr.geometry): what it refuses,
    the loaders and the estimator (``check_intrinsics``) refuse too; they add plausibility bounds."""
    import numpy as np

    from eprogdr.geometry import check_intrinsics, pinhole_violations

    p, args = _base()
    args[3][1][row] = value
    with pytest.raises(InputError, match=pnp_message):
        solve_pnp(*args)
    K = args[3][1].numpy()
    assert any(v[0] for v in pinhole_violations(K[None]))
    with pytest.raises(InputError, match=r"K: expected fx, fy > 0, K\[1,0\] = 0 and last row 0 0 1"):
        check_intrinsics(K)
    # an extreme focal length is no call error for PnP (it fails its RoI only) but is no camera as input
    K = p.K[1].numpy().copy()
    K[0, 0] = 1e9
    assert not any(v[0] for v in pinhole_violations(K[None]))
    with pytest.raises(InputError, match="focal lengths"):
        check_intrinsics(np.asarray(K))
