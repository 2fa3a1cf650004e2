"""Visible Surface Discrepancy (VSD) with the "step" cost and "bop19" visibility (Hodaň et al., ECCVW 2016;
BOP19; ``docs/metrics.md``).

Hand-written after ``bop_toolkit_lib/pose_error.vsd`` and ``visibility.py`` (the toolkit is not
installable next to numpy 2). Depth is rendered with :func:`eprogdr.render.render_depth` instead
of the toolkit's OpenGL renderer, so results agree with the toolkit to rendering tolerance.

Units: depth images, δ and the diameter in metres. With ``normalized_by_diameter`` (the BOP19
setting) the distance differences are divided by the diameter and τ is a fraction of it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh

from eprogdr.errors import InputError
from eprogdr.render import render_depth

#: τ of BOP19: 0.05, 0.10, ..., 0.50, built exactly as the toolkit builds it (``np.arange``),
#: so that the float values, and therefore strict comparisons at the thresholds, agree.
VSD_TAUS: tuple[float, ...] = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
#: δ of BOP19 for every dataset except ITODD (5 mm), in metres.
VSD_DELTA = 0.015


def depth_to_distance(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth (H, W) -> distance from the camera centre (H, W) float64, as ``depth_im_to_dist_im_fast``.

    Pixel centres are at integer coordinates; 0 (no depth) stays 0.
    """
    depth = np.asarray(depth)
    K = np.asarray(K, dtype=np.float64)
    h, w = depth.shape
    xs = (np.arange(w, dtype=np.float64)[None, :] - K[0, 2]) / K[0, 0]
    ys = (np.arange(h, dtype=np.float64)[:, None] - K[1, 2]) / K[1, 1]
    d = depth.astype(np.float64)
    return np.sqrt((xs * d) ** 2 + (ys * d) ** 2 + d**2)


def _visibility(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    # float32 difference as in the toolkit, so pixels at exactly δ fall on the same side.
    diff = dist_model.astype(np.float32) - dist_test.astype(np.float32)
    return ((diff <= delta) | (dist_test == 0)) & (dist_model > 0)


def visibility_mask_gt(dist_test: np.ndarray, dist_gt: np.ndarray, delta: float) -> np.ndarray:
    """"bop19" visibility of the GT-posed model: rendered and (not behind the test surface by
    more than δ, or no test depth). (H, W) -> (H, W) bool."""
    return _visibility(dist_test, dist_gt, delta)


def visibility_mask_est(
    dist_test: np.ndarray, dist_est: np.ndarray, visib_gt: np.ndarray, delta: float
) -> np.ndarray:
    """"bop19" visibility of the estimate-posed model, OR-ed with the GT-visible pixels it covers."""
    return _visibility(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))


def vsd_from_distances(
    dist_est: np.ndarray,
    dist_gt: np.ndarray,
    dist_test: np.ndarray,
    diameter: float,
    *,
    delta: float = VSD_DELTA,
    taus: Sequence[float] = VSD_TAUS,
    normalized_by_diameter: bool = True,
    cost_type: str = "step",
) -> np.ndarray:
    """VSD from distance images (:func:`depth_to_distance`; all (H, W), metres, 0 = nothing).

    Returns (len(taus),) errors in [0, 1]. ``cost_type``: "step" (BOP since 2017) or "tlinear"
    (min(d / τ, 1) per pixel).
    """
    shapes = {np.shape(dist_est), np.shape(dist_gt), np.shape(dist_test)}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise InputError(f"expected equal (H, W) shapes, got {shapes}", field="depth_est/depth_gt/depth_test")
    if cost_type not in ("step", "tlinear"):
        raise InputError(f"expected 'step' or 'tlinear', got {cost_type!r}", field="cost_type")
    visib_gt = visibility_mask_gt(dist_test, dist_gt, delta)
    visib_est = visibility_mask_est(dist_test, dist_est, visib_gt, delta)
    inter = visib_gt & visib_est
    union_count = int(np.count_nonzero(visib_gt | visib_est))
    if union_count == 0:
        return np.ones(len(taus))
    comp_count = union_count - int(np.count_nonzero(inter))

    dists = np.abs(dist_gt[inter] - dist_est[inter])
    if normalized_by_diameter:
        dists = dists / diameter
    errors = np.empty(len(taus))
    for i, tau in enumerate(taus):
        costs = (dists >= tau) if cost_type == "step" else np.minimum(dists / tau, 1.0)
        errors[i] = (float(np.sum(costs)) + comp_count) / float(union_count)
    return errors


def vsd_from_depths(
    depth_est: np.ndarray,
    depth_gt: np.ndarray,
    depth_test: np.ndarray,
    K: np.ndarray,
    diameter: float,
    *,
    delta: float = VSD_DELTA,
    taus: Sequence[float] = VSD_TAUS,
    normalized_by_diameter: bool = True,
    cost_type: str = "step",
) -> np.ndarray:
    """VSD from depth images (all (H, W), metres along z, 0 = nothing) -> (len(taus),) errors.

    Converts the three to distance images with ``K`` and calls :func:`vsd_from_distances`.
    """
    shapes = {np.shape(depth_est), np.shape(depth_gt), np.shape(depth_test)}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise InputError(f"expected equal (H, W) shapes, got {shapes}", field="depth_est/depth_gt/depth_test")
    return vsd_from_distances(
        depth_to_distance(depth_est, K),
        depth_to_distance(depth_gt, K),
        depth_to_distance(depth_test, K),
        diameter,
        delta=delta,
        taus=taus,
        normalized_by_diameter=normalized_by_diameter,
        cost_type=cost_type,
    )


def sphere_projections_overlap(radius: float, t_a: np.ndarray, t_b: np.ndarray) -> bool:
    """Whether the image projections of two spheres of ``radius`` centred at t_a, t_b (3,) overlap.

    The (rough) test of ``misc.overlapping_sphere_projections``, in normalised image coordinates;
    where it fails, ``eval_calc_errors`` sets VSD to 1 without rendering.
    """
    t_a = np.asarray(t_a, dtype=np.float64)
    t_b = np.asarray(t_b, dtype=np.float64)
    if t_a[2] == 0 or t_b[2] == 0:
        return False  # a centre on the camera plane has no projection (the toolkit's guard)
    proj_dist = np.linalg.norm(t_a[:2] / t_a[2] - t_b[:2] / t_b[2])
    return bool(proj_dist < radius * (1.0 / t_a[2] + 1.0 / t_b[2]))


def vsd(
    T_est: np.ndarray,
    T_gt: np.ndarray,
    depth_test: np.ndarray,
    K: np.ndarray,
    mesh: trimesh.Trimesh,
    diameter: float,
    *,
    delta: float = VSD_DELTA,
    taus: Sequence[float] = VSD_TAUS,
    normalized_by_diameter: bool = True,
    cost_type: str = "step",
    depth_gt: np.ndarray | None = None,
) -> np.ndarray:
    """VSD of ``T_est`` against ``T_gt`` (both ``T_cam_obj``, (4, 4) metres) -> (len(taus),).

    depth_test: (H, W) metres, the image's measured depth (0 = missing); the renders use its size.
    depth_gt: the render of the GT pose, when the caller caches it (it depends on the GT only).
    The evaluation (:mod:`eprogdr.metrics.evaluate`) caches distance images and calls
    :func:`vsd_from_distances` instead.
    """
    depth_test = np.asarray(depth_test)
    h, w = depth_test.shape
    depth_est = render_depth(mesh, np.asarray(T_est, dtype=np.float64), K, w, h)
    if depth_gt is None:
        depth_gt = render_depth(mesh, np.asarray(T_gt, dtype=np.float64), K, w, h)
    return vsd_from_depths(
        depth_est,
        depth_gt,
        depth_test,
        K,
        diameter,
        delta=delta,
        taus=taus,
        normalized_by_diameter=normalized_by_diameter,
        cost_type=cost_type,
    )
