"""Spanning-tree initialisation of unknown cameras and of objects (CosyPose: Labbé et al., ECCV 2020).

View groups are the connected components of the graph of linked view pairs; each group is
solved in its own frame (its own gauge) unless camera priors anchor it. Inside a group the
cameras are chained along a maximum spanning tree (weights: inlier counts, so the best-supported
pairs carry the chain) from a root camera at the identity; a group with camera priors is then
moved onto them (a rigid least-squares fit to the prior poses). Objects are the groups of
detections linked by inlier matches, plus world-frame agreement under the chained cameras (which
links views that RANSAC did not pair directly), each starting at its consensus component.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from eprogdr.geometry import invert_pose, make_pose
from sceneopt.frontend.association import (
    AssociationOptions,
    component_poses,
    group_with_view_exclusivity,
    hypotheses_from_groups,
    screened_distances,
)
from sceneopt.frontend.ransac import PairLink
from sceneopt.problem import ObjectHypothesis, SceneDetection


@dataclass(frozen=True, eq=False)
class Initialization:
    """Initial cameras (view_id -> T_world_cam), view groups, objects, and per group whether its
    gauge is free (True: no camera prior; the root camera sits at the identity)."""

    T_world_cam: dict[int, np.ndarray]
    view_groups: tuple[tuple[int, ...], ...]
    objects: tuple[ObjectHypothesis, ...]
    free_gauge: tuple[bool, ...]
    roots: tuple[int, ...]


def view_groups_from_links(view_ids: Sequence[int], links: Sequence[PairLink]) -> list[list[int]]:
    """Connected components of the view graph, each sorted, ordered by their smallest view id."""
    views = sorted(view_ids)
    pos = {v: i for i, v in enumerate(views)}
    if not views:
        return []
    rows = [pos[l.view_a] for l in links]
    cols = [pos[l.view_b] for l in links]
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(views), len(views)))
    _, labels = connected_components(graph, directed=False)
    groups: dict[int, list[int]] = {}
    for v in views:
        groups.setdefault(int(labels[pos[v]]), []).append(v)
    return sorted(groups.values(), key=lambda g: g[0])


def align_to_priors(T_world_cam: Mapping[int, np.ndarray], priors: Mapping[int, np.ndarray]) -> np.ndarray:
    """Rigid T (4, 4) minimising Σ over views with priors of ‖T·T_world_cam − prior‖ (rotation by the
    SVD projection of Σ R_p R_cᵀ, translation by the mean residual)."""
    common = [v for v in T_world_cam if v in priors]
    M = sum(priors[v][:3, :3] @ T_world_cam[v][:3, :3].T for v in common)
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    t = np.mean([priors[v][:3, 3] - R @ T_world_cam[v][:3, 3] for v in common], axis=0)
    return make_pose(R, t)


def chain_cameras(group: Sequence[int], links: Sequence[PairLink]) -> tuple[dict[int, np.ndarray], int]:
    """Cameras of one view group chained along a maximum spanning tree; returns (poses, root)."""
    views = sorted(group)
    pos = {v: i for i, v in enumerate(views)}
    inside = [l for l in links if l.view_a in pos and l.view_b in pos]
    if len(views) == 1 or not inside:
        return {views[0]: np.eye(4)}, views[0]
    n = len(views)
    # Maximum spanning tree by inlier count = minimum spanning tree on (big - count).
    big = 1 + max(l.n_inliers for l in inside)
    rows = [pos[l.view_a] for l in inside]
    cols = [pos[l.view_b] for l in inside]
    w = [big - l.n_inliers + 1e-6 * l.distance_sum for l in inside]
    tree = minimum_spanning_tree(coo_matrix((w, (rows, cols)), shape=(n, n))).tocoo()
    rel: dict[tuple[int, int], np.ndarray] = {}
    for l in inside:
        rel[(pos[l.view_a], pos[l.view_b])] = l.T_cama_camb
        rel[(pos[l.view_b], pos[l.view_a])] = invert_pose(l.T_cama_camb)
    sym = coo_matrix((np.ones(len(tree.row)), (tree.row, tree.col)), shape=(n, n))
    sym = sym + sym.T
    degree = np.asarray(sym.sum(1)).ravel()
    root = int(np.argmax(degree))
    order, pred = breadth_first_order(sym.tocsr(), root, directed=False, return_predecessors=True)
    poses = {views[root]: np.eye(4)}
    for i in order[1:]:
        p = int(pred[i])
        poses[views[int(i)]] = poses[views[p]] @ rel[(p, int(i))]
    return poses, views[root]


def _world_reach(
    i: np.ndarray, j: np.ndarray, view: np.ndarray, group: np.ndarray, threshold: float
) -> np.ndarray:
    """The world-frame agreement threshold of component pairs (i, j): −inf (never compared) within
    one view or across view groups."""
    return np.where((view[i] != view[j]) & (group[i] == group[j]), threshold, -np.inf)


def initialize_unknown_cameras(
    detections: Sequence[SceneDetection],
    view_ids: Sequence[int],
    links: Sequence[PairLink],
    symmetries: Mapping[int, np.ndarray],
    corners: Mapping[int, np.ndarray],
    options: AssociationOptions | None = None,
    camera_priors: Mapping[int, np.ndarray] | None = None,
    world_threshold: float | None = None,
) -> Initialization:
    """Cameras, view groups and objects from the RANSAC links (see the module docstring).

    world_threshold: agreement threshold (metres) for linking detections in the world frame
    under the chained cameras; default 1.5 x the association threshold (chaining adds error).
    """
    options = options or AssociationOptions()
    camera_priors = camera_priors or {}
    world_threshold = 1.5 * options.threshold if world_threshold is None else world_threshold
    groups = view_groups_from_links(view_ids, links)
    T_world_cam: dict[int, np.ndarray] = {}
    free, roots = [], []
    for g in groups:
        poses, root = chain_cameras(g, links)
        with_prior = [v for v in g if v in camera_priors]
        if with_prior:
            A = align_to_priors(poses, camera_priors)
            poses = {v: A @ T for v, T in poses.items()}
        free.append(not with_prior)
        roots.append(root)
        T_world_cam.update(poses)

    group_of = {v: gi for gi, g in enumerate(groups) for v in g}
    # RANSAC's matches name detections by SceneDetection.index (an id); the grouping below works on
    # positions in ``detections``.
    pos = {d.index: k for k, d in enumerate(detections)}
    edges = [(pos[a], pos[b], d) for l in links for (a, b, d) in l.matches]
    world = [np.einsum("ij,cjk->cik", T_world_cam[d.view_id], component_poses(d)) for d in detections]
    # World-frame agreement inside each group, for views RANSAC did not pair directly. One batched
    # distance matrix per label (as in associate_known_cameras), not one call per detection pair:
    # with many views the per-pair calls cost more than the RANSAC. Only component pairs of two
    # views of one group whose box centres allow a distance below the threshold are compared.
    for label in sorted({d.obj_id for d in detections}):
        idx = [k for k, d in enumerate(detections) if d.obj_id == label]
        if len(idx) < 2:
            continue
        flat = np.concatenate([world[i] for i in idx])
        starts = np.cumsum([0] + [len(world[i]) for i in idx[:-1]])
        views = np.array([detections[i].view_id for i in idx])
        grp = np.array([group_of[v] for v in views])
        owner = np.repeat(np.arange(len(idx)), [len(world[i]) for i in idx])
        reach = functools.partial(
            _world_reach, view=views[owner], group=grp[owner], threshold=world_threshold
        )
        d = screened_distances(flat, corners[label], symmetries[label], reach, world_threshold)
        # Detection level: the closest pair of their components.
        det_d = np.minimum.reduceat(np.minimum.reduceat(d, starts, axis=0), starts, axis=1)
        ok = (views[:, None] != views[None, :]) & (grp[:, None] == grp[None, :]) & (det_d < world_threshold)
        a, b = np.nonzero(np.triu(ok, 1))
        edges.extend((idx[i], idx[j], float(det_d[i, j])) for i, j in zip(a, b, strict=True))
    det_groups = group_with_view_exclusivity(len(detections), [d.view_id for d in detections], edges)
    objects = hypotheses_from_groups(detections, det_groups, world, symmetries, corners, options)
    return Initialization(T_world_cam, tuple(tuple(g) for g in groups), objects, tuple(free), tuple(roots))
