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
views carry a camera prior (whose relative pose is then also a hypothesis). Written here in NumPy
because CosyPose's implementation is C++/CUDA tied to its own tensors.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from eprogdr.geometry import invert_pose
from sceneopt.frontend.association import component_poses, component_sigmas
from sceneopt.frontend.symmetric_distance import symmetric_distance
from sceneopt.problem import Detection

_HYP_CHUNK = 4096


@dataclass(frozen=True)
class RansacOptions:
    """threshold: metres (mean symmetric corner distance), widened per match to gate_sigmas x the
    combined RMS corner uncertainty of its two components (0 disables). min_inliers: per view pair
    (3, CosyPose); min_inliers_with_prior: when both views have a camera prior. max_hypotheses per view pair;
    n_exact: hypotheses re-scored with the exact one-to-one matching; seed: for the subset."""

    threshold: float = 0.02
    gate_sigmas: float = 2.5
    min_inliers: int = 3
    min_inliers_with_prior: int = 1
    max_hypotheses: int = 30000
    n_exact: int = 16
    seed: int = 0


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


def _candidates(dets: Sequence[Detection], corners: Mapping[int, np.ndarray]) -> _Candidates:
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
            np.zeros(0, int), np.zeros(0, int), np.zeros((0, 4, 4)), np.zeros((0, 3)), np.zeros(0)
        )
    return _Candidates(
        np.array(det), np.array(label), np.concatenate(poses), np.concatenate(centres), np.concatenate(sigmas)
    )


def _centre_radius(corners: np.ndarray, symmetries: np.ndarray) -> float:
    """How far a symmetry can move the box centre (0 for symmetries about axes through it)."""
    c = corners.mean(0)
    moved = symmetries[:, :3, :3] @ c + symmetries[:, :3, 3]
    return float(np.max(np.linalg.norm(moved - c, axis=-1)))


def _greedy_one_to_one(da: np.ndarray, db: np.ndarray, dist: np.ndarray) -> list[tuple[int, int, float]]:
    used_a: set[int] = set()
    used_b: set[int] = set()
    out = []
    for k in np.argsort(dist, kind="stable"):
        a, b = int(da[k]), int(db[k])
        if a in used_a or b in used_b:
            continue
        used_a.add(a)
        used_b.add(b)
        out.append((a, b, float(dist[k])))
    return out


def ransac_pair(
    dets_a: Sequence[Detection],
    dets_b: Sequence[Detection],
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
    ma, mb = np.nonzero(ca.label[:, None] == cb.label[None, :])  # tentative matches (n_m,)
    min_inl = options.min_inliers if T_prior_ab is None else options.min_inliers_with_prior
    if len(ma) == 0:
        return None

    # Hypotheses: every match with every symmetry of its label.
    hyps = []
    T_b_inv = invert_pose(cb.T)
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

    radius = {
        int(lab): _centre_radius(corners[int(lab)], symmetries[int(lab)]) for lab in np.unique(ca.label)
    }
    slack = np.array([radius.get(int(lab), 0.0) for lab in ca.label[ma]])
    gate = np.maximum(
        options.threshold, options.gate_sigmas * np.sqrt(ca.sigma[ma] ** 2 + cb.sigma[mb] ** 2)
    )  # (n_m,)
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
    # Upper bound of the one-to-one count per hypothesis: distinct detections on the smaller side.
    n_h = len(H)
    big = int(max(da.max(), db.max())) + 1
    ua = np.unique(hs * big + da)
    ub = np.unique(hs * big + db)
    count_a = np.bincount(ua // big, minlength=n_h)
    count_b = np.bincount(ub // big, minlength=n_h)
    upper = np.minimum(count_a, count_b)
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
    return PairLink(view_a, view_b, H[h], tuple(matches))


def match_views(
    detections: Sequence[Detection],
    view_ids: Sequence[int],
    symmetries: Mapping[int, np.ndarray],
    corners: Mapping[int, np.ndarray],
    options: RansacOptions | None = None,
    camera_priors: Mapping[int, np.ndarray] | None = None,
) -> list[PairLink]:
    """RANSAC on every unordered view pair; returns the linked pairs.

    camera_priors: view_id -> prior T_world_cam, for the views that have one.
    """
    options = options or RansacOptions()
    camera_priors = camera_priors or {}
    by_view: dict[int, list[Detection]] = {v: [] for v in view_ids}
    for d in detections:
        by_view[d.view_id].append(d)
    links = []
    views = sorted(view_ids)
    for i, a in enumerate(views):
        for b in views[i + 1 :]:
            prior = None
            if a in camera_priors and b in camera_priors:
                prior = invert_pose(camera_priors[a]) @ camera_priors[b]
            link = ransac_pair(by_view[a], by_view[b], symmetries, corners, options, prior)
            if link is not None:
                links.append(link)
    return links
