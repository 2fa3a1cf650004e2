"""Association of detections to object instances when the cameras are known (CosyPose's object-candidate
matching: Labbé et al., ECCV 2020; ``docs/sceneopt.md``).

Every component of every detection is put into the world frame with its camera's pose; two
detections of one label (in different views) agree when some pair of their components is closer
than a threshold in the symmetry-aware mean corner distance (2 cm by default, as CosyPose; widened
to a few combined standard deviations for uncertain components). Agreeing pairs are merged greedily
in increasing distance (single linkage) under the rule that an object has at most one detection
per view, so a detection joins at most one object. Each object starts at the component that most
members agree with (a consensus over all components, so a detection whose wrong mode is weighted
highest does not set the initial pose), refined by the information-weighted mean of the agreeing
components: a single detection's error can put the start outside the narrow basin that tight
mixture components have, and the mixture solve does not recover from there. Only component pairs
whose box centres allow them to agree are compared (``screened_distances``, a KD-tree over the
label's world-frame centres): pairs within one instance and its close neighbours, not every pair
of the label's detections; the results are those of comparing every pair.

The same grouping and consensus are reused after RANSAC (``sceneopt.frontend.ransac``) with the edges it
found and the cameras that ``sceneopt.frontend.initialization`` chained.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from eprogdr.geometry import adjoint, invert_pose, se3_exp, se3_log
from sceneopt.frontend.components import corner_sigma
from sceneopt.frontend.symmetric_distance import symmetric_distance
from sceneopt.problem import ObjectHypothesis, SceneDetection

_CHUNK_ELEMENTS = 4_000_000
#: Likelihood floor of a detection with no component at a candidate (about its outlier weight x the
#: broad outlier density relative to an inlier's peak).
_CONSENSUS_EPS = 1e-3
#: Slack (m) on the centre screening so that a pair on the boundary is kept despite rounding.
_SCREEN_EPS = 1e-9


@dataclass(frozen=True)
class AssociationOptions:
    """threshold: metres, symmetric mean corner distance for two components to agree.
    gate_sigmas: the threshold of a component pair is widened to this many times the combined RMS
    corner uncertainty of their covariances (a far, uncertain view can still agree); 0 disables.
    min_detections: objects supported by fewer detections are dropped (1 keeps single-view objects).
    """

    threshold: float = 0.02
    gate_sigmas: float = 2.5
    min_detections: int = 1


def component_poses(det: SceneDetection) -> np.ndarray:
    """(C, 4, 4) ``T_cam_obj`` of a detection's components."""
    return np.stack([c.T_cam_obj for c in det.components])


def component_sigmas(det: SceneDetection, corners: np.ndarray) -> np.ndarray:
    """(C,) RMS corner displacement (m) of each component under its covariance."""
    return np.array([corner_sigma(c.covariance, corners) for c in det.components])


def widened_gate(
    sig_a: np.ndarray, sig_b: np.ndarray, threshold: float, gate_sigmas: float, cap: float = np.inf
) -> np.ndarray:
    """Agreement thresholds of pairs with RMS corner uncertainties σ_a, σ_b (broadcast):
    min(cap, max(threshold, gate_sigmas · sqrt(σ_a² + σ_b²)))."""
    return np.minimum(cap, np.maximum(threshold, gate_sigmas * np.sqrt(sig_a**2 + sig_b**2)))


def gates(sig_a: np.ndarray, sig_b: np.ndarray, options: AssociationOptions) -> np.ndarray:
    """(A, B) agreement thresholds of component pairs: max(threshold, k * sqrt(σ_a² + σ_b²))."""
    return widened_gate(sig_a[:, None], sig_b[None], options.threshold, options.gate_sigmas)


def pairwise_component_distances(
    poses: np.ndarray, corners: np.ndarray, symmetries: np.ndarray, other: np.ndarray | None = None
) -> np.ndarray:
    """Symmetric distances between every pose of ``poses`` (M, 4, 4) and ``other`` (N, 4, 4) -> (M, N).

    Chunked over rows so memory stays bounded for objects with many symmetries.
    """
    other = poses if other is None else other
    m, n = len(poses), len(other)
    a = np.repeat(poses, n, axis=0)
    b = np.tile(other, (m, 1, 1))
    return paired_distances(a, b, corners, symmetries).reshape(m, n)


def paired_distances(a: np.ndarray, b: np.ndarray, corners: np.ndarray, symmetries: np.ndarray) -> np.ndarray:
    """Symmetric distances of the pose pairs (a[k], b[k]) (N, 4, 4) each -> (N,), chunked over k."""
    out = np.empty(len(a))
    rows = max(1, _CHUNK_ELEMENTS // max(1, len(symmetries) * 12))
    for start in range(0, len(a), rows):
        out[start : start + rows] = symmetric_distance(
            a[start : start + rows], b[start : start + rows], corners, symmetries
        )[0]
    return out


def centre_radius(corners: np.ndarray, symmetries: np.ndarray) -> float:
    """How far a symmetry can move the box centre (0 for symmetries about axes through it)."""
    c = corners.mean(0)
    moved = symmetries[:, :3, :3] @ c + symmetries[:, :3, 3]
    return float(np.max(np.linalg.norm(moved - c, axis=-1)))


def screened_distances(
    poses: np.ndarray,
    corners: np.ndarray,
    symmetries: np.ndarray,
    reach: Callable[[np.ndarray, np.ndarray], np.ndarray],
    reach_max: float,
    directed: bool = False,
) -> np.ndarray:
    """(M, M) symmetric distances between the poses (M, 4, 4), computed only where they can matter.

    d(T1, T2) >= ‖c1 − c2‖ − r (the mean of the corner offsets is the centre offset, and a symmetry
    moves the centre by at most r, :func:`centre_radius`), so a pair whose centres are farther apart
    than its ``reach`` + r can never come within ``reach``: its entry is left at inf. ``reach(i, j)``
    gives each candidate pair's reach (vectorized over index arrays; −inf: a pair the caller never
    uses; it must be symmetric, as a gate is: pair (i < j) is screened by ``reach(i, j)`` in both
    directions); ``reach_max`` bounds it. The candidates come from a KD-tree over the world-frame box
    centres, so the symmetric distance is computed for the pairs near each other (the components of
    one instance and of any instance or wrong mode close to it) instead of all M² pairs of the label
    (every instance, outlier and far wrong mode against every other). Every entry that is computed
    equals :func:`pairwise_component_distances`' (same poses, same order). Only the upper triangle
    (i < j) is filled, unless ``directed``: then every kept pair both ways, and the diagonal.
    """
    m = len(poses)
    out = np.full((m, m), np.inf)
    if m == 0:
        return out
    c = corners.mean(0)
    centres = poses[:, :3, :3] @ c + poses[:, :3, 3]
    slack = centre_radius(corners, symmetries)
    pairs = cKDTree(centres).query_pairs(reach_max + slack + _SCREEN_EPS, output_type="ndarray")
    i, j = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
    lower = np.linalg.norm(centres[i] - centres[j], axis=-1) - slack
    keep = lower <= reach(i, j) + _SCREEN_EPS
    i, j = i[keep], j[keep]
    if directed:
        diag = np.arange(m)
        i, j = np.concatenate([diag, i, j]), np.concatenate([diag, j, i])
    if len(i):
        out[i, j] = paired_distances(poses[i], poses[j], corners, symmetries)
    return out


def _pair_gate(
    i: np.ndarray, j: np.ndarray, sigma: np.ndarray, view: np.ndarray, options: AssociationOptions
) -> np.ndarray:
    """The gate of the pairs (i, j), −inf for two poses of one view (never compared)."""
    g = widened_gate(sigma[i], sigma[j], options.threshold, options.gate_sigmas)
    return np.where(view[i] != view[j], g, -np.inf)


def _max_gate(sigma: np.ndarray, options: AssociationOptions) -> float:
    return float(max(options.threshold, options.gate_sigmas * np.sqrt(2.0) * sigma.max(initial=0.0)))


def group_with_view_exclusivity(
    n: int, view_of: Sequence[int], edges: Sequence[tuple[int, int, float]]
) -> list[list[int]]:
    """Greedy single-linkage grouping of ``n`` items: edges (i, j, distance) are taken in increasing
    distance and merge two groups only if they share no view. Returns groups (sorted lists)."""
    parent = list(range(n))
    views = [{int(view_of[i])} for i in range(n)]

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j, _ in sorted(edges, key=lambda e: (e[2], e[0], e[1])):
        ri, rj = find(i), find(j)
        if ri == rj or views[ri] & views[rj]:
            continue
        if len(views[ri]) < len(views[rj]):
            ri, rj = rj, ri
        parent[rj] = ri
        views[ri] |= views[rj]
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return sorted(groups.values(), key=lambda g: g[0])


def consensus_pose(
    members: Sequence[SceneDetection],
    world_poses: Sequence[np.ndarray],
    corners: np.ndarray,
    symmetries: np.ndarray,
    options: AssociationOptions,
) -> np.ndarray:
    """The world pose (4, 4) among all members' components that the members agree with most.

    world_poses[m]: (C_m, 4, 4) components of member m in the world frame. A candidate's support is
    Σ_m log(ε + max_k weight_mk x Gaussian kernel of its distance, zero beyond the gate), ties broken
    by the candidate's own weight and then by the detection score. The best candidate is then refined
    by :func:`fuse_poses` over the member components within its gate.
    """
    flat = np.concatenate(world_poses)
    owner = np.concatenate([np.full(len(p), m) for m, p in enumerate(world_poses)])
    weights = np.concatenate([[c.weight for c in det.components] for det in members])
    if len(members) == 1:
        return flat[0]
    sig = np.concatenate([component_sigmas(det, corners) for det in members])
    gate = gates(sig, sig, options)
    # (M, M); inf where the centres alone put a pair beyond its gate (its kernel is zero either way).
    d = screened_distances(
        flat, corners, symmetries, lambda i, j: gate[i, j], float(gate.max()), directed=True
    )
    # Soft agreement: a Gaussian kernel in units of the pair's combined uncertainty, so the
    # candidate in the middle of the cluster beats an equally heavy one at its edge.
    scale = np.maximum(gate / max(options.gate_sigmas, 1.0), 1e-6)
    kernel = np.where(d < gate, np.exp(-0.5 * (d / scale) ** 2), 0.0)
    # Support = Σ_m log(max_k w_mk kernel_mk + ε): a max-mixture log-likelihood, as a product over
    # members (a detection with no component near the candidate costs log ε), not a vote: a vote lets
    # three detections' wrong top modes outweigh a view that sees the truth clearly.
    support = np.zeros(len(flat))
    for m in range(len(members)):
        cols = owner == m
        support += np.log(np.max(kernel[:, cols] * weights[cols][None], axis=1) + _CONSENSUS_EPS)
    scores = np.array([members[o].score for o in owner])
    order = np.lexsort((-scores, -weights, -support))
    best = int(order[0])
    # Refine: information-weighted mean of each member's component nearest the candidate (within the
    # gate), each aligned to its symmetry copy nearest it. A candidate is one detection's estimate;
    # the fused pose is well inside every inlier's basin, which the mixture solve needs.
    chosen = []
    for m in range(len(members)):
        cols = np.nonzero(owner == m)[0]
        ok = cols[d[best, cols] < gate[best, cols]]
        if len(ok):
            k = ok[np.argmin(d[best, ok])]
            chosen.append((flat[k], members[m].components[k - cols[0]].covariance))
    return fuse_poses(flat[best], chosen, corners, symmetries)


def fuse_poses(
    start: np.ndarray,
    poses_covs: Sequence[tuple[np.ndarray, np.ndarray]],
    corners: np.ndarray,
    symmetries: np.ndarray,
    iterations: int = 5,
) -> np.ndarray:
    """argmin_X Σ_m ‖Log(X⁻¹ Z_m S_m)‖²_{Σ_m} by Gauss-Newton from ``start`` (4, 4), with S_m the
    symmetry copy of Z_m nearest X; poses_covs: (Z_m (4, 4), Σ_m (6, 6) of ξ in Z_m Exp(ξ))."""
    if len(poses_covs) < 2:
        return start
    Z = np.stack([z for z, _ in poses_covs])
    covs = np.stack([c for _, c in poses_covs])
    X = start
    for _ in range(iterations):
        _, s_idx = symmetric_distance(Z, X[None], corners, symmetries)
        S = symmetries[s_idx]
        Ad = adjoint(invert_pose(S))  # covariance of the copy Z S: Ad(S⁻¹) Σ Ad(S⁻¹)ᵀ
        info = np.linalg.inv(Ad @ covs @ np.swapaxes(Ad, -1, -2))
        e = se3_log(invert_pose(X) @ Z @ S)  # (M, 6), tangent at X ≈ tangent at Z S
        delta = np.linalg.solve(info.sum(0), np.einsum("mij,mj->i", info, e))
        X = X @ se3_exp(delta)
        if np.abs(delta).max() < 1e-12:
            break
    return X


def associate_known_cameras(
    detections: Sequence[SceneDetection],
    T_world_cam: Mapping[int, np.ndarray],
    symmetries: Mapping[int, np.ndarray],
    corners: Mapping[int, np.ndarray],
    options: AssociationOptions | None = None,
) -> tuple[ObjectHypothesis, ...]:
    """Group detections (with known cameras) into object hypotheses; see the module docstring.

    detections: any subset of a scene's detections; hypotheses name them by ``SceneDetection.index``.
    T_world_cam: view_id -> (4, 4). Returns the hypotheses ordered by their first detection.
    """
    options = options or AssociationOptions()
    world = [np.einsum("ij,cjk->cik", T_world_cam[det.view_id], component_poses(det)) for det in detections]
    edges: list[tuple[int, int, float]] = []
    labels = sorted({det.obj_id for det in detections})
    for label in labels:
        idx = [i for i, det in enumerate(detections) if det.obj_id == label]
        if len(idx) < 2:
            continue
        flat = np.concatenate([world[i] for i in idx])
        starts = np.cumsum([0] + [len(world[i]) for i in idx[:-1]])
        views = np.array([detections[i].view_id for i in idx])
        sig = np.concatenate([component_sigmas(detections[i], corners[label]) for i in idx])
        owner = np.repeat(np.arange(len(idx)), [len(world[i]) for i in idx])
        view_c = views[owner]
        # A detection pair agrees when some component pair is within its gate, and its edge is their
        # closest component pair: every component pair within the widest gate of the two detections
        # is needed, no other (screened by the box centres: about linear in the views).
        sig_det = np.maximum.reduceat(sig, starts)[owner]
        reach = functools.partial(_pair_gate, sigma=sig_det, view=view_c, options=options)
        d = screened_distances(flat, corners[label], symmetries[label], reach, _max_gate(sig_det, options))
        ratio = d / gates(sig, sig, options)
        # Detection level: the closest pair of components (rows/columns grouped by detection).
        det_r = np.minimum.reduceat(np.minimum.reduceat(ratio, starts, axis=0), starts, axis=1)
        det_d = np.minimum.reduceat(np.minimum.reduceat(d, starts, axis=0), starts, axis=1)
        a, b = np.nonzero(np.triu(det_r < 1.0, 1) & (views[:, None] != views[None, :]))
        edges.extend((idx[i], idx[j], float(det_d[i, j])) for i, j in zip(a, b, strict=True))
    groups = group_with_view_exclusivity(len(detections), [d.view_id for d in detections], edges)
    return hypotheses_from_groups(detections, groups, world, symmetries, corners, options)


def hypotheses_from_groups(
    detections: Sequence[SceneDetection],
    groups: Sequence[Sequence[int]],
    world: Sequence[np.ndarray],
    symmetries: Mapping[int, np.ndarray],
    corners: Mapping[int, np.ndarray],
    options: AssociationOptions,
) -> tuple[ObjectHypothesis, ...]:
    """One :class:`ObjectHypothesis` per group (groups smaller than ``min_detections`` dropped)."""
    out = []
    for g in groups:
        if len(g) < options.min_detections:
            continue
        label = detections[g[0]].obj_id
        T = consensus_pose(
            [detections[i] for i in g],
            [world[i] for i in g],
            corners[label],
            symmetries[label],
            options,
        )
        ids = tuple(sorted(int(detections[i].index) for i in g))
        out.append(ObjectHypothesis(obj_id=label, detections=ids, T_world_obj_init=T))
    return tuple(out)
