"""Compress a pose distribution into a few Gaussian mixture components plus an outlier component.

Samples the mode contradicts are not trusted: a sample whose box centre lies along the mode's
viewing ray outside the mode's own depth interval (the mode's depth ± ``depth_sigmas`` Laplace
standard deviations of that depth, plus the box's half diagonal so that any other orientation of
an object overlapping the mode's is allowed) is where the estimator's own fit at its optimum says
the object cannot be. An RGB-only posterior whose density stays almost flat along the ray (an
improper depth likelihood) puts most of its importance mass there, metres away, by volume rather
than by density: with the shipped estimator 97 % of the weight of the median RGB-only distribution,
the heaviest sample a median 8.9 m from the mode while the modes are 6.5 cm from the truth. Such
samples become no component: their mass is dropped before clustering (the kept components share
``1 - outlier_weight`` as always), so the detection's factor keeps the mode with its own Laplace
depth uncertainty, which is what triangulation across views needs. Different rotations and other
modes at the same depth (a flipped mug, a turned bottle) are never contradicted.

The trusted samples are clustered greedily: the first centre is the distribution's mode, then the heaviest
unassigned sample is each new centre; every sample within the clustering radius of a centre, by the
symmetry-aware corner distance, joins it. The mode's cluster keeps the mode as its mean: it is the
solver's optimum, while a mean of importance-weighted samples carries their Monte-Carlo noise (with
a few hundred samples and a low effective sample size, centimetres). Every other cluster gets a
weighted SE(3) mean by iterated Log/Exp, with every sample first aligned to its symmetry copy
nearest the current mean (so a spread along a continuous symmetry becomes one component). Each
cluster's covariance is the weighted sample covariance in the tangent at its mean, floored by the
Laplace covariance so it is never smaller, and its weight is its posterior mass. The ``k_max`` heaviest
clusters are kept and share ``1 - outlier_weight``; the outlier component is a broad Gaussian on
the top component.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from eprogdr.distribution import PoseDistribution
from eprogdr.errors import InputError
from eprogdr.geometry import hat, invert_pose, is_rotation, se3_exp, se3_log
from sceneopt.frontend.symmetric_distance import symmetric_distance
from sceneopt.problem import MixtureComponent, SceneDetection


@dataclass(frozen=True)
class ComponentOptions:
    """How distributions become mixture components.

    k_max: most components kept per detection (the outlier component comes on top).
    outlier_weight: prior mass of "this detection is wrong" (5 %: a wrong label or a false
        detection is rare, but must not drag an object).
    outlier_sigma_rot (rad), outlier_sigma_trans (m): standard deviations of the broad outlier
        Gaussian. 30° / 0.2 m is an order of magnitude wider than a single-view pose error
        (≈1–3°, 1–2 cm) so it never competes near a real mode, while its gradient at a wrong
        mode (∝ 1/σ²) is ~10⁻³ of an inlier's, so a wrong detection barely pulls.
    cluster_radius: floor of the clustering radius (m, symmetric mean corner distance; 2 cm is
        CosyPose's "same object" threshold).
    cluster_sigmas: the radius is also at least this many standard deviations of the corner
        displacement under the Laplace covariance (a unimodal posterior stays one component) ...
    cluster_radius_max_fraction: ... but at most this fraction of the bounding-box diagonal (a
        degenerate Laplace covariance must not merge distinct modes).
    min_component_mass: clusters lighter than this (fraction of the total mass) are dropped; when all
        are, the detection gets one broad component (all its samples about the mode).
    mean_iterations: Log/Exp iterations of the SE(3) mean.
    max_leaders: clustering stops after this many clusters (heaviest samples first); samples left
        over from a diffuse cloud are not represented (the outlier component covers them).
    depth_sigmas: a sample is contradicted by the mode when its box centre's depth along the mode's
        ray is farther from the mode's than this many Laplace standard deviations of that depth plus
        the box's half diagonal (3.29: the two-sided 99.9 % level of a Gaussian); None trusts
        every sample.
    mode_level: samples inside the mode's Laplace region at this level (squared Mahalanobis under
        the Laplace covariance ≤ the χ²₆ quantile, nearest symmetric copy) join the mode's cluster
        (None: only those within the clustering radius).
    """

    k_max: int = 4
    outlier_weight: float = 0.05
    outlier_sigma_rot: float = float(np.deg2rad(30.0))
    outlier_sigma_trans: float = 0.2
    cluster_radius: float = 0.02
    cluster_sigmas: float = 3.0
    cluster_radius_max_fraction: float = 0.25
    min_component_mass: float = 0.01
    mean_iterations: int = 30
    max_leaders: int = 64
    depth_sigmas: float | None = 3.29
    mode_level: float | None = 0.99

    def __post_init__(self) -> None:
        for name in ("k_max", "max_leaders", "mean_iterations"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"must be >= 1, got {getattr(self, name)}", field=name)
        if not 0.0 <= self.outlier_weight < 1.0:
            raise InputError(f"must be in [0, 1), got {self.outlier_weight}", field="outlier_weight")
        for name in (
            "outlier_sigma_rot",
            "outlier_sigma_trans",
            "cluster_radius",
            "cluster_sigmas",
            "cluster_radius_max_fraction",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"must be finite and > 0, got {value}", field=name)
        if self.depth_sigmas is not None and not (np.isfinite(self.depth_sigmas) and self.depth_sigmas > 0):
            raise InputError(
                f"must be finite and > 0, or None, got {self.depth_sigmas}", field="depth_sigmas"
            )

    @property
    def outlier_covariance(self) -> np.ndarray:
        """(6, 6) diagonal covariance of the outlier component, [ω, v] order."""
        return np.diag([self.outlier_sigma_rot**2] * 3 + [self.outlier_sigma_trans**2] * 3)


def _check_spd(cov: np.ndarray, field: str) -> None:
    if not np.all(np.isfinite(cov)):
        raise InputError("computed covariance is not finite", field=field)
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise InputError("computed covariance is not symmetric positive definite", field=field) from None


def _check_geometry(symmetries: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sym = np.asarray(symmetries, dtype=np.float64)
    if sym.ndim != 3 or sym.shape[1:] != (4, 4) or sym.shape[0] < 1:
        raise InputError(f"expected shape (S, 4, 4) with S >= 1, got {sym.shape}", field="symmetries")
    if not np.all(np.isfinite(sym)) or not np.all(is_rotation(sym[:, :3, :3], 1e-5)):
        raise InputError("must be finite rigid transforms", field="symmetries")
    pts = np.asarray(corners, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 1 or not np.all(np.isfinite(pts)):
        raise InputError(f"expected finite (P, 3) points, got shape {pts.shape}", field="corners")
    return sym, pts


def corner_sigma(covariance: np.ndarray, corners: np.ndarray) -> float:
    """RMS displacement (m) of the corners (P, 3) under the tangent covariance (6, 6) [ω, v]."""
    J = np.concatenate([-hat(corners), np.broadcast_to(np.eye(3), (len(corners), 3, 3))], axis=-1)  # (P,3,6)
    return float(np.sqrt(np.mean(np.einsum("pij,jk,pik->p", J, covariance, J))))


def contradicted_by_mode(
    X: np.ndarray, mode: np.ndarray, laplace: np.ndarray, corners: np.ndarray, sigmas: float
) -> np.ndarray:
    """(M,) True where a sample X (M, 4, 4) lies along the mode's ray outside its depth interval.

    The depth is that of the box centre along the mode's viewing ray; its standard deviation at the
    mode comes from the Laplace covariance (6, 6) [ω, v] (the centre moves by R (ω x c + v)); the
    interval is ± (sigmas x that deviation + the box's half diagonal).
    """
    c = corners.mean(0)
    centre = mode[:3, :3] @ c + mode[:3, 3]
    dist = float(np.linalg.norm(centre))
    if dist <= 0.0:
        return np.zeros(len(X), dtype=bool)
    ray = centre / dist
    J = mode[:3, :3] @ np.concatenate([-hat(c), np.eye(3)], axis=-1)  # (3, 6): centre in the camera
    sigma = float(np.sqrt(max(ray @ J @ laplace @ J.T @ ray, 0.0)))
    half_diagonal = 0.5 * float(np.linalg.norm(corners.max(0) - corners.min(0)))
    depth = (X[:, :3, :3] @ c + X[:, :3, 3]) @ ray
    return np.abs(depth - dist) > sigmas * sigma + half_diagonal


def _floor_covariance(sample_cov: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """The smallest Σ (in the floor's whitened eigenbasis) with Σ ⪰ floor and Σ ⪰ sample_cov."""
    L = np.linalg.cholesky(floor)
    Linv = np.linalg.inv(L)
    A = Linv @ sample_cov @ Linv.T
    lam, U = np.linalg.eigh(0.5 * (A + A.T))
    out = L @ (U * np.maximum(lam, 1.0)) @ U.T @ L.T
    return 0.5 * (out + out.T)


def _cluster_mean(
    X: np.ndarray, w: np.ndarray, centre: np.ndarray, symmetries: np.ndarray, corners: np.ndarray, iters: int
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted SE(3) mean of symmetry-aligned samples X: (M, 4, 4), w: (M,) -> (mean, tangents (M, 6))."""
    mu = centre
    wn = w / w.sum()
    for _ in range(iters):
        _, best = symmetric_distance(X, mu, corners, symmetries)
        xi = se3_log(invert_pose(mu)[None] @ X @ symmetries[best])
        step = wn @ xi
        mu = mu @ se3_exp(step)
        if np.max(np.abs(step)) < 1e-12:
            break
    _, best = symmetric_distance(X, mu, corners, symmetries)
    xi = se3_log(invert_pose(mu)[None] @ X @ symmetries[best])
    return mu, xi


def compress_distribution(
    dist: PoseDistribution,
    symmetries: np.ndarray,
    corners: np.ndarray,
    options: ComponentOptions | None = None,
) -> tuple[tuple[MixtureComponent, ...], float, np.ndarray]:
    """Cluster a distribution's weighted samples into at most ``k_max`` components.

    symmetries: (S, 4, 4) with the identity first; corners: (P, 3) model-frame points (the 8
    bounding-box corners). Returns (components sorted by decreasing weight, outlier weight,
    outlier covariance (6, 6)); component weights sum to ``1 - outlier_weight``.
    """
    opt = options or ComponentOptions()
    sym, pts = _check_geometry(symmetries, corners)
    X = np.asarray(dist.samples, dtype=np.float64)
    if not np.all(np.isfinite(X)):
        raise InputError("pose samples contain NaN or inf", field="samples")
    logw = np.asarray(dist.log_weights, dtype=np.float64)
    if np.any(np.isnan(logw)):
        raise InputError("log weights contain NaN", field="log_weights")
    laplace = np.asarray(dist.covariance, dtype=np.float64)
    mode = np.asarray(dist.mode, dtype=np.float64)
    keep = np.isfinite(logw)
    if opt.depth_sigmas is not None:
        keep &= ~contradicted_by_mode(X, mode, laplace, pts, opt.depth_sigmas)
    if not np.any(keep):
        # Every sample is contradicted by the mode: the mode with its Laplace covariance is all the
        # distribution says that can be trusted.
        comp = MixtureComponent(T_cam_obj=mode, covariance=laplace, weight=1.0 - opt.outlier_weight)
        return (comp,), float(opt.outlier_weight), opt.outlier_covariance
    X, w = X[keep], np.exp(logw[keep] - np.max(logw[keep]))
    # Re-orthonormalise float32 samples so Log/Exp are exact.
    U, _, Vt = np.linalg.svd(X[:, :3, :3])
    X[:, :3, :3] = U @ Vt
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    radius = max(
        opt.cluster_radius,
        min(opt.cluster_sigmas * corner_sigma(laplace, pts), opt.cluster_radius_max_fraction * diag),
    )

    order = np.argsort(-w)
    label = np.full(len(w), -1)
    d, best = symmetric_distance(X, mode, pts, sym)
    label[d <= radius] = 0
    if opt.mode_level is not None:
        # Samples inside the mode's own Laplace region are the mode's spread, not other modes: as
        # separate narrow components they become false modes that the max-sum solve locks onto
        # across views (with the shipped estimator's RGB-D output, 4 components of ~0.25 each per
        # detection, 5-16 cm apart, where its Laplace rotation sigma is ~47°).
        xi = se3_log(invert_pose(mode)[None] @ X @ sym[best])
        m2 = np.einsum("ni,ij,nj->n", xi, np.linalg.inv(laplace), xi)
        label[m2 <= chi2.ppf(opt.mode_level, 6)] = 0
    centres = [mode]
    for i in order:
        if label[i] >= 0:
            continue
        if len(centres) >= opt.max_leaders:
            break  # the rest of a diffuse cloud: too light to become one of the k_max components
        free = np.flatnonzero(label < 0)
        d, _ = symmetric_distance(X[free], X[i], pts, sym)
        label[free[d <= radius]] = len(centres)
        label[i] = len(centres)
        centres.append(X[i])
    clustered = label >= 0
    mass = np.bincount(label[clustered], weights=w[clustered], minlength=len(centres)) / w.sum()
    kept = [int(c) for c in np.argsort(-mass)[: opt.k_max] if mass[c] >= opt.min_component_mass]
    clusters = [(label == c, centres[c], float(mass[c]), c == 0) for c in kept]
    if not clusters:
        # A diffuse posterior (every cluster lighter than min_component_mass, e.g. rotations spread over
        # SO(3)) is still a detection: one broad component, the weighted spread of all its samples
        # about the mode.
        clusters = [(np.ones(len(w), bool), mode, 1.0, True)]
    total = sum(c[2] for c in clusters)

    R_mode = mode[:3, :3]
    comps = []
    for members, centre, m, at_mode in clusters:
        iterations = 0 if at_mode else opt.mean_iterations
        mu, xi = _cluster_mean(X[members], w[members], centre, sym, pts, iterations)
        wm = w[members] / w[members].sum()
        sample_cov = (xi * wm[:, None]).T @ xi
        # Laplace covariance transported to the mean: the same object-centred perturbation, expressed
        # in the camera-frame directions (invariant to symmetries that rotate about the model origin).
        G = np.kron(np.eye(2), mu[:3, :3].T @ R_mode)
        cov = _floor_covariance(sample_cov, G @ laplace @ G.T)
        _check_spd(cov, f"components[{len(comps)}].covariance")
        comps.append(
            MixtureComponent(
                T_cam_obj=mu, covariance=cov, weight=float((1.0 - opt.outlier_weight) * m / total)
            )
        )
    return tuple(comps), float(opt.outlier_weight), opt.outlier_covariance


def make_detection(
    index: int,
    view_id: int,
    dist: PoseDistribution,
    symmetries: np.ndarray,
    corners: np.ndarray,
    options: ComponentOptions | None = None,
) -> SceneDetection:
    """A :class:`SceneDetection` (index, view, label, score, compressed mixture, source distribution)."""
    comps, w_out, cov_out = compress_distribution(dist, symmetries, corners, options)
    return SceneDetection(
        index=int(index),
        view_id=int(view_id),
        obj_id=dist.obj_id,
        score=dist.score,
        components=comps,
        outlier_weight=w_out,
        outlier_covariance=cov_out,
        distribution=dist,
    )
