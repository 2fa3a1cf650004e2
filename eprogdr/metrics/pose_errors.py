"""Pose errors of the BOP toolkit (bop_toolkit ``pose_error.py``; ``docs/metrics.md``), vectorized over
vertices, estimates and symmetries.

Hand-written rather than imported: the reference toolkit is not on PyPI and pins ``numpy<2``.
Each function follows the toolkit's order of operations (``bop_toolkit_lib/pose_error.py``:
transform with ``R p + t``, project with ``K [R | t]``, compose symmetries as ``R_gt R_s``,
``R_gt t_s + t_gt``) so that the results agree with it to floating-point tolerance.

Units: poses ``T_cam_obj`` (4, 4) and points in metres, so ``te``, ``add``, ``adi`` and ``mssd``
return metres (multiply by 1000 for the millimetres the toolkit prints); ``re`` returns degrees,
as the toolkit does; ``proj`` and ``mspd`` return pixels. The AR score divides metric errors
by the object diameter (in metres too), which makes them unit-free.

Shapes: leading dimensions ``...`` broadcast between ``T_est`` and ``T_gt`` for re/te/add/adi/
proj; ``mssd``/``mspd`` take one ground-truth pose (4, 4) and any number of estimates
``(..., 4, 4)``, with the symmetry transforms ``syms: (S, 4, 4)`` (identity first, metres).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from eprogdr.errors import InputError
from eprogdr.geometry import rotation_angle

# Bound on the size of the (estimates, symmetries, vertices, 3) temporaries of mssd/mspd: small
# enough (512 KiB) to stay in cache, which makes the chunked loop faster than larger blocks.
_MAX_CHUNK_ELEMS = 1 << 16


def _as_poses(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise InputError(f"expected (..., 4, 4) poses, got shape {T.shape}", field=name)
    return T


def _as_points(pts: np.ndarray) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(f"expected (N, 3) model points with N > 0, got shape {pts.shape}", field="pts")
    return pts


def _transform(R: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """R: (..., 3, 3), t: (..., 3), pts: (N, 3) -> (..., N, 3) = R p + t."""
    return pts @ np.swapaxes(R, -1, -2) + t[..., None, :]


def _project(K: np.ndarray, R: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Pixels (..., N, 2) of pts (N, 3) under K [R | t], as ``misc.project_pts``."""
    P = K @ np.concatenate([R, t[..., :, None]], axis=-1)  # (..., 3, 4)
    uvw = pts @ np.swapaxes(P[..., :, :3], -1, -2) + P[..., None, :, 3]
    return uvw[..., :2] / uvw[..., 2:3]


def re(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Rotation error in degrees: angle of R_est R_gt^T. R_est, R_gt: (..., 3, 3) -> (...)."""
    R_est = np.asarray(R_est, dtype=np.float64)
    R_gt = np.asarray(R_gt, dtype=np.float64)
    return np.rad2deg(rotation_angle(R_est @ np.swapaxes(R_gt, -1, -2)))


def te(t_est: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """Translation error ||t_est - t_gt|| in the units of t (metres). (..., 3) -> (...)."""
    return np.linalg.norm(np.asarray(t_gt, dtype=np.float64) - np.asarray(t_est, dtype=np.float64), axis=-1)


def add(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """ADD: mean over vertices of ||T_est p - T_gt p||. T: (..., 4, 4), pts: (N, 3) -> (...) metres."""
    T_est, T_gt, pts = _as_poses(T_est, "T_est"), _as_poses(T_gt, "T_gt"), _as_points(pts)
    pe = _transform(T_est[..., :3, :3], T_est[..., :3, 3], pts)
    pg = _transform(T_gt[..., :3, :3], T_gt[..., :3, 3], pts)
    return np.linalg.norm(pe - pg, axis=-1).mean(axis=-1)


def adi(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """ADI (ADD-S): mean over GT-posed vertices of the distance to the nearest estimate-posed vertex.

    T: (..., 4, 4), pts: (N, 3) -> (...) metres. One k-d tree per pose pair (scipy cKDTree).
    """
    T_est, T_gt, pts = _as_poses(T_est, "T_est"), _as_poses(T_gt, "T_gt"), _as_points(pts)
    shape = np.broadcast_shapes(T_est.shape[:-2], T_gt.shape[:-2])
    Te = np.broadcast_to(T_est, shape + (4, 4)).reshape(-1, 4, 4)
    Tg = np.broadcast_to(T_gt, shape + (4, 4)).reshape(-1, 4, 4)
    out = np.empty(len(Te))
    for i in range(len(Te)):
        pe = _transform(Te[i, :3, :3], Te[i, :3, 3], pts)
        pg = _transform(Tg[i, :3, :3], Tg[i, :3, 3], pts)
        nn_dists, _ = cKDTree(pe).query(pg, k=1)
        out[i] = nn_dists.mean()
    return out.reshape(shape)


def proj(T_est: np.ndarray, T_gt: np.ndarray, K: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Mean 2D distance in pixels between the projected vertices. T: (..., 4, 4), K: (3, 3) -> (...)."""
    T_est, T_gt, pts = _as_poses(T_est, "T_est"), _as_poses(T_gt, "T_gt"), _as_points(pts)
    K = np.asarray(K, dtype=np.float64)
    ue = _project(K, T_est[..., :3, :3], T_est[..., :3, 3], pts)
    ug = _project(K, T_gt[..., :3, :3], T_gt[..., :3, 3], pts)
    return np.linalg.norm(ue - ug, axis=-1).mean(axis=-1)


def _symmetric_gt(T_gt: np.ndarray, syms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """GT composed with each symmetry: R_gt R_s (S, 3, 3) and R_gt t_s + t_gt (S, 3)."""
    syms = _as_poses(syms, "syms")
    if syms.ndim != 3 or len(syms) == 0:
        raise InputError(
            f"expected (S, 4, 4) with S >= 1 (identity first), got shape {syms.shape}", field="syms"
        )
    R_gt, t_gt = T_gt[:3, :3], T_gt[:3, 3]
    R_sym = R_gt @ syms[:, :3, :3]
    t_sym = syms[:, :3, 3] @ R_gt.T + t_gt
    return R_sym, t_sym


def _min_over_syms_of_max_dist(x_est: np.ndarray, x_gt_sym_fn, n_sym: int) -> np.ndarray:
    """min_s max_n ||x_est[e, n] - x_gt_sym[s, n]||, chunked over s.

    x_est: (E, N, D); x_gt_sym_fn(s0, s1) -> (s1 - s0, N, D). Returns (E,).
    """
    E, N = x_est.shape[:2]
    chunk = max(1, _MAX_CHUNK_ELEMS // max(1, E * N * x_est.shape[2]))
    best = np.full(E, np.inf)
    for s0 in range(0, n_sym, chunk):
        s1 = min(n_sym, s0 + chunk)
        x_gt = x_gt_sym_fn(s0, s1)  # (C, N, D)
        diff = x_est[:, None] - x_gt[None]  # (E, C, N, D)
        # max of squared distances, one sqrt at the end: sqrt is monotone, so min/max commute with it.
        d2 = np.einsum("ecnd,ecnd->ecn", diff, diff).max(axis=-1)  # (E, C)
        best = np.minimum(best, d2.min(axis=1))
    return np.sqrt(best)


def mssd(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray, syms: np.ndarray) -> np.ndarray:
    """MSSD: min over symmetries of the max over vertices of the 3D distance, metres.

    T_est: (..., 4, 4); T_gt: (4, 4); pts: (N, 3); syms: (S, 4, 4) -> (...).
    """
    T_est, T_gt, pts = _as_poses(T_est, "T_est"), _as_poses(T_gt, "T_gt"), _as_points(pts)
    if T_gt.shape != (4, 4):
        raise InputError(f"expected one (4, 4) pose, got shape {T_gt.shape}", field="T_gt")
    shape = T_est.shape[:-2]
    Te = T_est.reshape(-1, 4, 4)
    R_sym, t_sym = _symmetric_gt(T_gt, syms)
    pe = _transform(Te[:, :3, :3], Te[:, :3, 3], pts)  # (E, N, 3)
    out = _min_over_syms_of_max_dist(pe, lambda a, b: _transform(R_sym[a:b], t_sym[a:b], pts), len(R_sym))
    return out.reshape(shape)


def mspd(T_est: np.ndarray, T_gt: np.ndarray, K: np.ndarray, pts: np.ndarray, syms: np.ndarray) -> np.ndarray:
    """MSPD: min over symmetries of the max over vertices of the projected distance, pixels.

    T_est: (..., 4, 4); T_gt: (4, 4); K: (3, 3); pts: (N, 3); syms: (S, 4, 4) -> (...).
    """
    T_est, T_gt, pts = _as_poses(T_est, "T_est"), _as_poses(T_gt, "T_gt"), _as_points(pts)
    if T_gt.shape != (4, 4):
        raise InputError(f"expected one (4, 4) pose, got shape {T_gt.shape}", field="T_gt")
    K = np.asarray(K, dtype=np.float64)
    shape = T_est.shape[:-2]
    Te = T_est.reshape(-1, 4, 4)
    R_sym, t_sym = _symmetric_gt(T_gt, syms)
    ue = _project(K, Te[:, :3, :3], Te[:, :3, 3], pts)  # (E, N, 2)
    out = _min_over_syms_of_max_dist(
        ue, lambda a, b: _project(K, R_sym[a:b], t_sym[a:b], pts), len(R_sym)
    )
    return out.reshape(shape)


def centres_within_diameter(t_est: np.ndarray, t_gt: np.ndarray, diameter: float) -> np.ndarray:
    """The early-out of ``eval_calc_errors`` for ADD/ADI/MSSD: False where ||t_est - t_gt|| >= diameter.

    Where False, the toolkit records an infinite error without computing it. (..., 3) -> (...) bool.
    """
    return te(t_est, t_gt) < diameter
