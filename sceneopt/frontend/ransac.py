"""Relative camera poses for unknown cameras: symmetry-aware RANSAC over view pairs (CosyPose:
Labbé et al., ECCV 2020).

For a view pair (a, b), every component of every detection is a candidate, and every pair of
candidates with the same label is a tentative match. If candidates α (in a) and β (in b) are the
same object, T_ab = T_aα S T_bβ⁻¹ for some symmetry S of it. Instead of CosyPose's random seeds
(a second match picking S), every (match, S) hypothesis is generated and scored; a seeded random
subset is used only above ``max_hypotheses``. This covers every hypothesis CosyPose can draw, and
the argmax over all of them has no "first hypothesis can never win" quirk (``hypothesis_id > 0``
in cosypose_cext.cpp).

Scoring: a match (α′, β′) is an inlier of T_ab if d_sym(T_aα′, T_ab T_bβ′) ≤ 2 cm (mean corner
distance). All (hypothesis, match) pairs are first screened with a lower bound of d_sym from the
box centres (mean_i ‖x_i‖ ≥ ‖mean_i x_i‖, minus how far a symmetry moves the centre), so the full
distance over symmetries and corners is computed for few pairs. Inliers are made one-to-one at
the detection level greedily in increasing distance (exactly for the best hypotheses by an upper
bound); the score is (n_inliers, −Σ distance). A pair is linked with ≥ 3 inliers, or ≥ 1 when both
views carry a camera prior (whose relative pose is then also a hypothesis). The winning hypothesis is
then refitted to all its inliers at once (LO-RANSAC, ``_refit``). Written here in NumPy
because CosyPose's implementation is C++/CUDA tied to its own tensors.

Which pairs (``select_pairs``): matching every pair is O(V²) RANSACs, each a few tens of ms, which
made a 120-view scene take 24 min. A pair can only link if its labels allow ``min_inliers``
one-to-one matches (Σ_label min(n_a, n_b), an exact bound), so the others are never tried; of the
rest, each view is matched with ``max_neighbours`` partners (half its best-sharing, nearest-id
views; half spread over the equally-sharing rest, for long-range links), plus a maximum spanning
tree of the sharing graph so the tried pairs connect every view that could connect. When a tried
pair fails and leaves the linked graph split, further pairs across the split are tried, best-sharing
first, at most ``max_neighbours`` more per view. Scenes of up to ``max_neighbours`` + 1 views are
matched on every pair, as before. Each view's candidates are built once, not once per pair.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from eprogdr.errors import InputError
from eprogdr.geometry import invert_pose
from sceneopt.frontend.association import centre_radius, component_poses, component_sigmas, widened_gate
from sceneopt.frontend.symmetric_distance import symmetric_distance
from sceneopt.problem import SceneDetection

_HYP_CHUNK = 4096


@dataclass(frozen=True)
class RansacOptions:
    """threshold: metres (mean symmetric corner distance), widened per match to gate_sigmas x the
    combined RMS corner uncertainty of its two components (0 disables), but never beyond max_gate
    (metres). Why the cap: a relative camera pose voted for by matches that agree only to within D
    is itself known only to within about D, and every fused pose it places moves by as much; with
    broad distributions (RGB only: RMS corner σ of decimetres) an uncapped gate is wider than the
    scene, so any three detections "agree" and wrong cameras get linked. 0.05 m is measured
    (``bench/pipeline.py`` on a tuning split, seed 4242, the shipped demo models, unknown cameras,
    sum of the fused-minus-single AR over GT/detector boxes x RGB/RGB-D): cap 0.03 m +0.30, 0.04 m
    +0.45, 0.05 m +0.48, 0.06 m +0.44. Below it, correct matches of RGB-only detections (whose
    depths along the ray are off by centimetres) fail the gate and their views stay unplaced; above
    it, wrong links start to win. ``unplaced_views`` re-tests every placed camera against the same
    gate after the solve, and a view it rejects keeps its single-view rows. min_inliers: per view pair
    (3, CosyPose); min_inliers_with_prior: when both views have a camera prior. max_hypotheses per view pair;
    n_exact: hypotheses re-scored with the exact one-to-one matching; seed: for the subset.
    max_neighbours: views each view is matched with (its best-sharing ones, see ``select_pairs``);
    None matches every pair that shares enough labels. refit_rounds: least-squares refits of the winning
    hypothesis to its inliers (LO-RANSAC, ``_refit``; 0: the hypothesis as drawn)."""

    threshold: float = 0.02
    gate_sigmas: float = 2.5
    max_gate: float = 0.05
    min_inliers: int = 3
    min_inliers_with_prior: int = 1
    max_hypotheses: int = 30000
    n_exact: int = 16
    seed: int = 0
    max_neighbours: int | None = 8
    refit_rounds: int = 3

    def __post_init__(self) -> None:
        if not self.max_gate >= self.threshold:
            raise InputError(
                f"expected max_gate >= threshold ({self.threshold}), got {self.max_gate!r}", field="max_gate"
            )
        k = self.max_neighbours
        if k is not None and (isinstance(k, bool) or not isinstance(k, int) or k < 1):
            raise InputError(f"expected a positive integer or None, got {k!r}", field="max_neighbours")
        r = self.refit_rounds
        if isinstance(r, bool) or not isinstance(r, int) or r < 0:
            raise InputError(f"expected an integer >= 0, got {r!r}", field="refit_rounds")


@dataclass(frozen=True, eq=False)
class PairLink:
    """A linked view pair: T_cama_camb (4, 4) and the one-to-one inlier matches
    (detection index in a, detection index in b, distance in metres)."""

    view_a: int
    view_b: int
    T_cama_camb: np.ndarray
    matches: tuple[tuple[int, int, float], ...]

    @property
    def n_inliers(self) -> int:
        return len(self.matches)

    @property
    def distance_sum(self) -> float:
        return float(sum(m[2] for m in self.matches))


@dataclass(frozen=True, eq=False)
class _Candidates:
    det: np.ndarray  # (n,) detection index
    label: np.ndarray  # (n,)
    T: np.ndarray  # (n, 4, 4) T_cam_obj
    centre: np.ndarray  # (n, 3) box centre in the camera frame
    sigma: np.ndarray  # (n,) RMS corner uncertainty (m)
    T_inv: np.ndarray  # (n, 4, 4) T_obj_cam, the inverse of T


def _candidates(dets: Sequence[SceneDetection], corners: Mapping[int, np.ndarray]) -> _Candidates:
    det, label, poses, centres, sigmas = [], [], [], [], []
    for d in dets:
        sigmas.append(component_sigmas(d, corners[d.obj_id]))
        P = component_poses(d)
        c = corners[d.obj_id].mean(0)
        det.extend([d.index] * len(P))
        label.extend([d.obj_id] * len(P))
        poses.append(P)
        centres.append(P[:, :3, :3] @ c + P[:, :3, 3])
    if not dets:
        return _Candidates(
            np.zeros(0, int),
            np.zeros(0, int),
            np.zeros((0, 4, 4)),
            np.zeros((0, 3)),
            np.zeros(0),
            np.zeros((0, 4, 4)),
        )
    T = np.concatenate(poses)
    return _Candidates(
        np.array(det), np.array(label), T, np.concatenate(centres), np.concatenate(sigmas), invert_pose(T)
    )


def match_gates(sig_a: np.ndarray, sig_b: np.ndarray, options: RansacOptions) -> np.ndarray:
    """Inlier thresholds (m) of matches whose components have RMS corner uncertainties σ_a, σ_b."""
    return widened_gate(sig_a, sig_b, options.threshold, options.gate_sigmas, options.max_gate)


def _one_to_one_bound(hs: np.ndarray, da: np.ndarray, db: np.ndarray, n_h: int) -> np.ndarray:
    """(n_h,) upper bound of the one-to-one inlier count of each hypothesis from its (hypothesis,
    detection a, detection b) pairs: the distinct detections on the side with fewer."""
    if len(hs) == 0:
        return np.zeros(n_h, dtype=np.int64)
    big = int(max(da.max(), db.max())) + 1
    count_a = np.bincount(np.unique(hs * big + da) // big, minlength=n_h)
    count_b = np.bincount(np.unique(hs * big + db) // big, minlength=n_h)
    return np.minimum(count_a, count_b)


def _reachable(hs: np.ndarray, da: np.ndarray, db: np.ndarray, n_h: int, min_inl: int) -> np.ndarray:
    """(len(hs),) True for the pairs of hypotheses that may still reach ``min_inl`` inliers."""
    return (_one_to_one_bound(hs, da, db, n_h) >= min_inl)[hs]


def _one_to_one(da: np.ndarray, db: np.ndarray, dist: np.ndarray) -> list[int]:
    """Positions of the pairs kept by the greedy one-to-one matching, in increasing distance."""
    used_a: set[int] = set()
    used_b: set[int] = set()
    out = []
    for k in np.argsort(dist, kind="stable"):
        a, b = int(da[k]), int(db[k])
        if a in used_a or b in used_b:
            continue
        used_a.add(a)
        used_b.add(b)
        out.append(int(k))
    return out


def _greedy_one_to_one(da: np.ndarray, db: np.ndarray, dist: np.ndarray) -> list[tuple[int, int, float]]:
    return [(int(da[k]), int(db[k]), float(dist[k])) for k in _one_to_one(da, db, dist)]


def ransac_pair(
    dets_a: Sequence[SceneDetection],
    dets_b: Sequence[SceneDetection],
    symmetries: Mapping[int, np.ndarray],
    corners: Mapping[int, np.ndarray],
    options: RansacOptions | None = None,
    T_prior_ab: np.ndarray | None = None,
) -> PairLink | None:
    """The best relative pose T_cama_camb of two views, or None if fewer inliers than required.

    dets_a / dets_b: the detections of views a and b (their ``index`` fields are global).
    T_prior_ab: relative pose from camera priors of both views (relaxes the inlier minimum).
    """
    options = options or RansacOptions()
    if not dets_a or not dets_b:
        return None
    view_a, view_b = dets_a[0].view_id, dets_b[0].view_id
    ca, cb = _candidates(dets_a, corners), _candidates(dets_b, corners)
    return _ransac_candidates(view_a, view_b, ca, cb, symmetries, corners, options, T_prior_ab)


def _ransac_candidates(
    view_a: int,
    view_b: int,
    ca: _Candidates,
    cb: _Candidates,
    symmetries: Mapping[int, np.ndarray],
    corners: Mapping[int, np.ndarray],
    options: RansacOptions,
    T_prior_ab: np.ndarray | None,
) -> PairLink | None:
    """``ransac_pair`` on candidates built beforehand (once per view by ``match_views``)."""
    ma, mb = np.nonzero(ca.label[:, None] == cb.label[None, :])  # tentative matches (n_m,)
    min_inl = options.min_inliers if T_prior_ab is None else options.min_inliers_with_prior
    if len(ma) == 0:
        return None

    # Hypotheses: every match with every symmetry of its label.
    hyps = []
    T_b_inv = cb.T_inv
    for label in np.unique(ca.label[ma]):
        sel = ca.label[ma] == label
        S = symmetries[int(label)]
        H = np.einsum("mij,sjk,mkl->msil", ca.T[ma[sel]], S, T_b_inv[mb[sel]])
        hyps.append(H.reshape(-1, 4, 4))
    if T_prior_ab is not None:
        hyps.append(np.asarray(T_prior_ab, dtype=np.float64)[None])
    H = np.concatenate(hyps)
    if len(H) > options.max_hypotheses:
        rng = np.random.default_rng(options.seed)
        keep = np.sort(rng.choice(len(H) - (T_prior_ab is not None), options.max_hypotheses, replace=False))
        if T_prior_ab is not None:
            keep = np.append(keep, len(H) - 1)
        H = H[keep]

    radius = {int(lab): centre_radius(corners[int(lab)], symmetries[int(lab)]) for lab in np.unique(ca.label)}
    slack = np.array([radius.get(int(lab), 0.0) for lab in ca.label[ma]])
    gate = match_gates(ca.sigma[ma], cb.sigma[mb], options)  # (n_m,)
    # Screening: (hypothesis, match) pairs whose centre lower bound is within the threshold.
    hs, ms = [], []
    for start in range(0, len(H), _HYP_CHUNK):
        Hc = H[start : start + _HYP_CHUNK]
        moved = np.einsum("hij,mj->hmi", Hc[:, :3, :3], cb.centre[mb]) + Hc[:, None, :3, 3]
        lb = np.linalg.norm(moved - ca.centre[ma][None], axis=-1) - slack[None]
        h, m = np.nonzero(lb <= gate[None])
        hs.append(h + start)
        ms.append(m)
    hs, ms = np.concatenate(hs), np.concatenate(ms)
    # The bound on the work where no hypothesis can find support: a hypothesis whose screened
    # matches name fewer than min_inl distinct detections on either side can never link the pair,
    # so its exact distances are not computed; when none is left, the pair costs only the screening.
    keep = _reachable(hs, ca.det[ma[ms]], cb.det[mb[ms]], len(H), min_inl)
    hs, ms = hs[keep], ms[keep]
    if len(hs) == 0:
        return None
    dist = np.full(len(hs), np.inf)
    labels_m = ca.label[ma[ms]]
    for label in np.unique(labels_m):
        sel = labels_m == label
        T1 = ca.T[ma[ms[sel]]]
        T2 = H[hs[sel]] @ cb.T[mb[ms[sel]]]
        dist[sel] = symmetric_distance(T1, T2, corners[int(label)], symmetries[int(label)])[0]
    inl = dist <= gate[ms]
    hs, da, db, dist = hs[inl], ca.det[ma[ms[inl]]], cb.det[mb[ms[inl]]], dist[inl]
    if len(hs) == 0:
        return None
    n_h = len(H)
    upper = _one_to_one_bound(hs, da, db, n_h)
    dsum = np.bincount(hs, weights=dist, minlength=n_h)
    order = np.lexsort((dsum, -upper))[: options.n_exact]
    best_key, best = None, None
    for h in order:
        if upper[h] < min_inl or (best_key is not None and upper[h] < best_key[0]):
            continue
        sel = hs == h
        matches = _greedy_one_to_one(da[sel], db[sel], dist[sel])
        key = (len(matches), -sum(m[2] for m in matches))
        if best_key is None or key > best_key:
            best_key, best = key, (int(h), matches)
    if best is None or best_key[0] < min_inl:
        return None
    h, matches = best
    T_ab = H[h]
    if options.refit_rounds:
        inliers = functools.partial(
            _inliers, ca=ca, cb=cb, ma=ma, mb=mb, gate=gate, symmetries=symmetries, corners=corners
        )
        T_ab, matches = _refit(T_ab, inliers, ca, cb, symmetries, corners, options.refit_rounds)
    return PairLink(view_a, view_b, T_ab, tuple(matches))


def _inliers(
    T_ab: np.ndarray,
    ca: _Candidates,
    cb: _Candidates,
    ma: np.ndarray,
    mb: np.ndarray,
    gate: np.ndarray,
    symmetries: Mapping[int, np.ndarray],
    corners: Mapping[int, np.ndarray],
) -> tuple[list[tuple[int, int, float]], list[tuple[int, int, int]]]:
    """One hypothesis' one-to-one inliers among the tentative matches (ma, mb): the detection-level
    matches (as ``PairLink.matches``) and, for each, (candidate in a, candidate in b, symmetry index)."""
    dist = np.full(len(ma), np.inf)
    sym = np.zeros(len(ma), dtype=np.int64)
    labels = ca.label[ma]
    for label in np.unique(labels):
        sel = labels == label
        dist[sel], sym[sel] = symmetric_distance(
            ca.T[ma[sel]], T_ab @ cb.T[mb[sel]], corners[int(label)], symmetries[int(label)]
        )
    inl = np.flatnonzero(dist <= gate)
    kept = inl[_one_to_one(ca.det[ma[inl]], cb.det[mb[inl]], dist[inl])]
    matches = [(int(ca.det[ma[k]]), int(cb.det[mb[k]]), float(dist[k])) for k in kept]
    return matches, [(int(ma[k]), int(mb[k]), int(sym[k])) for k in kept]


def _refit(
    T_ab: np.ndarray,
    inliers: Callable[[np.ndarray], tuple[list[tuple[int, int, float]], list[tuple[int, int, int]]]],
    ca: _Candidates,
    cb: _Candidates,
    symmetries: Mapping[int, np.ndarray],
    corners: Mapping[int, np.ndarray],
    rounds: int,
) -> tuple[np.ndarray, list[tuple[int, int, float]]]:
    """Local optimisation of the winning hypothesis (LO-RANSAC: Chum, Matas and Kittler, DAGM 2003):
    T_ab is refitted to all its inliers at once, the weighted least-squares rigid motion taking
    each inlier's box corners in b (T_bβ X) onto their symmetric copy in a (T_aα S* X), weights
    1 / (σ_a² + σ_b²), and the inliers are found again; a refit is kept while it has at least as
    many inliers. Why: a hypothesis is one match's relative pose, so it carries that one pair's
    rotation error (degrees), which moves every other object in the view by centimetres and sets
    the solver off from a basin the sharper distributions may not reach; the fit averages the
    errors of every inlier. Measured (``bench/pipeline.py``, shipped demo models, unknown cameras,
    fused AR): on two tuning splits (seeds 4242 and 4243, six cells) +0.011 in all, RGB-D +0.005 to
    +0.006 per cell, RGB only −0.016 to +0.006. A fit weighted by each match's full covariance instead
    (an RGB-only component's depth along its ray hardly counting) was tried and measured worse: −0.013
    in all, −0.045 on one RGB-only cell."""
    matches, cands = inliers(T_ab)
    for _ in range(rounds):
        src, dst, w = [], [], []
        for i, j, s in cands:
            X = corners[int(ca.label[i])]
            A = ca.T[i] @ symmetries[int(ca.label[i])][s]
            dst.append(X @ A[:3, :3].T + A[:3, 3])
            src.append(X @ cb.T[j][:3, :3].T + cb.T[j][:3, 3])
            w.append(np.full(len(X), 1.0 / max(ca.sigma[i] ** 2 + cb.sigma[j] ** 2, 1e-12)))
        T_new = _weighted_rigid_fit(np.concatenate(src), np.concatenate(dst), np.concatenate(w))
        new_matches, new_cands = inliers(T_new)
        if len(new_matches) < len(matches):
            break
        T_ab, matches, cands = T_new, new_matches, new_cands
    return T_ab, matches


def _weighted_rigid_fit(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> np.ndarray:
    """T (4, 4) minimising Σ w ‖R src + t − dst‖² (src, dst: (N, 3); w: (N,)): Kabsch on the
    weighted centroids, the rotation by scipy's ``Rotation.align_vectors``."""
    w = w / w.sum()
    c_src, c_dst = w @ src, w @ dst
    if len(src) < 3 or np.allclose(src - c_src, 0.0):
        R = np.eye(3)
    else:
        R = Rotation.align_vectors(dst - c_dst, src - c_src, weights=w)[0].as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, c_dst - R @ c_src
    return T


class _UnionFind:
    def __init__(self, items: Sequence[int]) -> None:
        self.parent = {v: v for v in items}

    def find(self, v: int) -> int:
        while self.parent[v] != v:
            self.parent[v] = self.parent[self.parent[v]]
            v = self.parent[v]
        return v

    def union(self, a: int, b: int) -> bool:
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return False
        self.parent[max(ra, rb)] = min(ra, rb)
        return True


def shared_counts(view_labels: Mapping[int, Sequence[int]]) -> dict[tuple[int, int], int]:
    """Σ_label min(n_a(label), n_b(label)) for every pair a < b of views that share a label: the most
    one-to-one inliers RANSAC can find between them (matches pair detections of the same label)."""
    views = sorted(view_labels)
    labels = sorted({int(lab) for v in views for lab in view_labels[v]})
    col = {lab: j for j, lab in enumerate(labels)}
    counts = np.zeros((len(views), len(labels)), dtype=np.int64)
    for i, v in enumerate(views):
        for lab in view_labels[v]:
            counts[i, col[int(lab)]] += 1
    share = np.minimum(counts[:, None, :], counts[None, :, :]).sum(-1)
    rows, cols = np.nonzero(np.triu(share, 1))
    return {(views[i], views[j]): int(share[i, j]) for i, j in zip(rows, cols, strict=True)}


def _pair_order(pair: tuple[int, int], share: int) -> tuple[int, int, int, int]:
    # Best-sharing first; among equals, the closer view ids (captures are usually numbered along
    # the camera path, so near ids see the scene from near viewpoints); then by id, deterministic.
    a, b = pair
    return (-share, abs(b - a), a, b)


def _neighbours(ranked: list[tuple[int, int]], share: Mapping[tuple[int, int], int], k: int) -> list:
    """k of a view's ranked partners: the first half in rank order (best-sharing, nearest ids), the
    rest spread evenly over the partners that share as much as the k-th ranked one. When many views
    share equally (every view sees the whole scene) the k nearest would make a band graph whose
    spanning tree chains the cameras through ~V/k hops, accumulating their errors; the spread
    picks add long-range links, so few hops join any two views."""
    if len(ranked) <= k:
        return ranked
    near = (k + 1) // 2
    floor = share[ranked[k - 1]]
    ties = [p for p in ranked[near:] if share[p] >= floor]
    pos = np.unique(np.round(np.linspace(0, len(ties) - 1, k - near)).astype(int))
    return ranked[:near] + [ties[i] for i in pos]


def eligible_pairs(
    view_labels: Mapping[int, Sequence[int]],
    options: RansacOptions | None = None,
    prior_views: Sequence[int] = (),
) -> dict[tuple[int, int], int]:
    """The pairs (a < b) that can link, with their shared-label count: those whose count reaches the
    inlier minimum (``min_inliers_with_prior`` when both views are in ``prior_views``). Any other
    pair would be rejected by RANSAC after its work, so it is not tried."""
    options = options or RansacOptions()
    with_prior = set(prior_views)
    out = {}
    for (a, b), n in shared_counts(view_labels).items():
        need = options.min_inliers_with_prior if a in with_prior and b in with_prior else options.min_inliers
        if n >= max(1, need):
            out[(a, b)] = n
    return out


def select_pairs(
    view_labels: Mapping[int, Sequence[int]],
    options: RansacOptions | None = None,
    prior_views: Sequence[int] = (),
) -> list[tuple[int, int]]:
    """The view pairs (a < b, sorted) that ``match_views`` tries first.

    view_labels: view_id -> the obj_id of each of its detections. Of the ``eligible_pairs``, each
    view keeps its ``options.max_neighbours`` best-sharing partners (ties: nearer view ids first),
    and a maximum spanning tree of the sharing graph (by shared count, Kruskal in the same order) is
    added, so every two views joined by eligible pairs are joined by selected ones. With
    ``max_neighbours`` None, or at most ``max_neighbours`` + 1 views, every eligible pair is kept.
    """
    options = options or RansacOptions()
    pairs = eligible_pairs(view_labels, options, prior_views)
    k = options.max_neighbours
    if k is None:
        return sorted(pairs)
    partners: dict[int, list[tuple[int, int]]] = {v: [] for v in view_labels}
    for pair in pairs:
        partners[pair[0]].append(pair)
        partners[pair[1]].append(pair)
    chosen: set[tuple[int, int]] = set()
    for v in view_labels:
        chosen.update(_neighbours(sorted(partners[v], key=lambda p: _pair_order(p, pairs[p])), pairs, k))
    # The k nearest neighbours alone can split into cliques (groups of views that share more among
    # themselves than with anyone outside); the spanning tree keeps them joined.
    uf = _UnionFind(list(view_labels))
    for pair in sorted(pairs, key=lambda p: _pair_order(p, pairs[p])):
        if uf.union(*pair):
            chosen.add(pair)
    return sorted(chosen)


def match_views(
    detections: Sequence[SceneDetection],
    view_ids: Sequence[int],
    symmetries: Mapping[int, np.ndarray],
    corners: Mapping[int, np.ndarray],
    options: RansacOptions | None = None,
    camera_priors: Mapping[int, np.ndarray] | None = None,
) -> list[PairLink]:
    """RANSAC on the view pairs of ``select_pairs``, then on pairs across any split that failed pairs
    left (see the module docstring); returns the linked pairs sorted by (view_a, view_b).

    camera_priors: view_id -> prior T_world_cam, for the views that have one.
    """
    options = options or RansacOptions()
    camera_priors = camera_priors or {}
    by_view: dict[int, list[SceneDetection]] = {v: [] for v in view_ids}
    for d in detections:
        by_view[d.view_id].append(d)
    view_labels = {v: [d.obj_id for d in dets] for v, dets in by_view.items()}
    cands = {v: _candidates(dets, corners) for v, dets in by_view.items()}
    prior_views = [v for v in view_ids if v in camera_priors]
    links: dict[tuple[int, int], PairLink] = {}
    uf = _UnionFind(list(view_ids))

    def attempt(a: int, b: int) -> None:
        prior = None
        if a in camera_priors and b in camera_priors:
            prior = invert_pose(camera_priors[a]) @ camera_priors[b]
        link = _ransac_candidates(a, b, cands[a], cands[b], symmetries, corners, options, prior)
        if link is not None:
            links[(a, b)] = link
            uf.union(a, b)

    first = select_pairs(view_labels, options, prior_views)
    for a, b in first:
        attempt(a, b)
    if options.max_neighbours is not None:
        # Repair: a selected pair whose RANSAC failed may have split the linked graph where other,
        # untried pairs would join it. Try those across the split, best-sharing first, with at most
        # max_neighbours more tries per view, so a view that links with nobody costs O(k), not O(V).
        pairs = eligible_pairs(view_labels, options, prior_views)
        tried = set(first)
        budget = dict.fromkeys(view_ids, options.max_neighbours)
        for a, b in sorted(set(pairs) - tried, key=lambda p: _pair_order(p, pairs[p])):
            if uf.find(a) == uf.find(b) or budget[a] == 0 or budget[b] == 0:
                continue
            budget[a] -= 1
            budget[b] -= 1
            attempt(a, b)
    return [links[p] for p in sorted(links)]
