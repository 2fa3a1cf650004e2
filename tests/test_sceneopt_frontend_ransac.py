"""Which view pairs RANSAC matches with unknown cameras (unknown cameras must scale).

``select_pairs`` keeps only pairs whose labels allow the inlier minimum, caps each view at its
``max_neighbours`` best-sharing partners and stays connected; ``match_views`` builds each view's
candidates once, repairs a split left by failed pairs, and gives the same result as matching every
pair on a small scene.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, shortest_path

import sceneopt.frontend.ransac as ransac
from eprogdr.errors import InputError
from eprogdr.geometry import invert_pose, make_pose, se3_log, so3_exp
from eprogdr.simulate import SimulatorConfig, simulate_distributions
from sceneopt.frontend.components import make_detection
from sceneopt.frontend.ransac import (
    RansacOptions,
    eligible_pairs,
    match_views,
    select_pairs,
    shared_counts,
)
from sceneopt.pipeline import PipelineOptions, build_problems, object_geometry, optimize_scenes
from tests.sceneopt_fixtures import make_dataset, models


def _n_components(views, pairs) -> int:
    pos = {v: i for i, v in enumerate(sorted(views))}
    rows = [pos[a] for a, _ in pairs]
    cols = [pos[b] for _, b in pairs]
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(pos), len(pos)))
    return int(connected_components(g, directed=False)[0])


def test_shared_counts_bound_the_one_to_one_matches():
    labels = {0: [1, 1, 2], 1: [1, 2, 2], 2: [3], 3: [1, 1, 1]}
    assert shared_counts(labels) == {(0, 1): 2, (0, 3): 2, (1, 3): 1}  # view 2 shares nothing


def test_only_pairs_that_share_enough_labels_are_selected():
    labels = {0: [1, 2, 3], 1: [1, 2, 3], 2: [1, 2], 3: [4, 5, 6], 4: [4, 5, 6, 1]}
    pairs = select_pairs(labels, RansacOptions(max_neighbours=None))
    # 3 one-to-one inliers are needed without priors: (0, 2) shares 2 labels, (0, 3) none.
    assert pairs == [(0, 1), (3, 4)]
    # With priors on both views one inlier links a pair, so label-sharing pairs become eligible.
    with_priors = select_pairs(labels, RansacOptions(max_neighbours=None), prior_views=[0, 1, 2, 4])
    assert with_priors == [(0, 1), (0, 2), (0, 4), (1, 2), (1, 4), (2, 4), (3, 4)]
    for a, b in with_priors:
        assert set(labels[a]) & set(labels[b])


def test_each_view_keeps_at_most_k_partners_and_the_graph_stays_connected():
    # Two cliques (labels 1-3 and 4-6) that share much within themselves; only views 9 and 10 both
    # hold label 7, three times: the k best-sharing partners alone would split the scene in two.
    labels = {v: [1, 1, 2, 2, 3, 3] for v in range(10)} | {v: [4, 4, 5, 5, 6, 6] for v in range(10, 20)}
    labels[9] = labels[9] + [7, 7, 7]
    labels[10] = labels[10] + [7, 7, 7]
    k = 3
    pairs = select_pairs(labels, RansacOptions(max_neighbours=k))
    assert (9, 10) in pairs  # the spanning tree's bridge
    assert _n_components(labels, pairs) == 1
    eligible = eligible_pairs(labels, RansacOptions())
    assert set(pairs) <= set(eligible)
    # Per view: its own k picks, the picks of others that chose it, and tree edges; O(k) in total.
    assert len(pairs) <= len(labels) * k + len(labels) - 1
    assert len(pairs) < len(eligible)


def test_equal_sharing_views_get_long_range_links():
    # Every view sees the whole scene: the k nearest ids alone would form a band of ~V/k hops.
    n, k = 60, 8
    labels = {v: [1, 2, 3, 4] for v in range(n)}
    pairs = select_pairs(labels, RansacOptions(max_neighbours=k))
    assert _n_components(labels, pairs) == 1
    assert len(pairs) <= n * k
    g = coo_matrix((np.ones(len(pairs)), tuple(np.array(pairs).T)), shape=(n, n))
    hops = shortest_path(g, directed=False, unweighted=True)
    assert hops.max() <= 4
    # The nearest ids stay among each view's partners (they see the scene from nearby).
    assert all((v, v + 1) in pairs for v in range(n - 1))


def test_small_scenes_match_every_eligible_pair():
    labels = {v: [1, 2, 3] for v in range(5)}
    assert select_pairs(labels, RansacOptions()) == sorted(eligible_pairs(labels, RansacOptions()))


def test_max_neighbours_is_checked():
    for bad in (0, -1, 2.5, True):
        with pytest.raises(InputError, match="max_neighbours"):
            RansacOptions(max_neighbours=bad)


def _scene_detections(n_views: int, spec: list[int]):
    ds = make_dataset({1: spec}, n_views=n_views, known_cameras=False)
    dists = simulate_distributions(ds, "test", SimulatorConfig.preset("exact"), seed=0)
    syms, corners = object_geometry(models())
    dets = [
        make_detection(
            i, d.im_id, d.distribution, syms[d.distribution.obj_id], corners[d.distribution.obj_id]
        )
        for i, d in enumerate(dists)
    ]
    return ds, dets, syms, corners


def _record_pairs(monkeypatch, fail=()):
    """Record the pairs RANSAC runs on; the pairs in ``fail`` are made to fail."""
    calls, real = [], ransac._ransac_candidates

    def spy(view_a, view_b, *args):
        calls.append((view_a, view_b))
        return None if (view_a, view_b) in fail else real(view_a, view_b, *args)

    monkeypatch.setattr(ransac, "_ransac_candidates", spy)
    return calls


def test_match_views_runs_ransac_only_on_selected_label_sharing_pairs(monkeypatch):
    ds, dets, syms, corners = _scene_detections(8, [1, 2, 3, 4, 5, 6])
    # View 7 keeps only two detections: it can never reach 3 inliers and must not be tried.
    dets = [d for d in dets if d.view_id != 7 or d.obj_id in (1, 2)]
    dets = [dataclasses.replace(d, index=i) for i, d in enumerate(dets)]
    calls = _record_pairs(monkeypatch)
    options = RansacOptions(max_neighbours=2)
    links = match_views(dets, list(range(8)), syms, corners, options)
    view_labels = {v: [d.obj_id for d in dets if d.view_id == v] for v in range(8)}
    assert calls == select_pairs(view_labels, options)  # every selected pair linked: no repair tries
    assert all(7 not in c for c in calls)
    assert len(set(calls)) == len(calls)
    assert _n_components(range(7), [(ln.view_a, ln.view_b) for ln in links]) == 1


def test_a_failed_pair_that_splits_the_graph_is_repaired(monkeypatch):
    ds, dets, syms, corners = _scene_detections(6, [1, 2, 3, 4])
    options = RansacOptions(max_neighbours=1)
    view_labels = {v: [d.obj_id for d in dets if d.view_id == v] for v in range(6)}
    first = select_pairs(view_labels, options)
    # Fail every selected pair touching view 5: only a repair pair can link it.
    fail = {p for p in first if 5 in p}
    calls = _record_pairs(monkeypatch, fail)
    links = match_views(dets, list(range(6)), syms, corners, options)
    repaired = [c for c in calls if c not in first]
    assert repaired and all(5 in c for c in repaired)
    assert len(repaired) <= options.max_neighbours  # the repair budget of view 5
    assert _n_components(range(6), [(ln.view_a, ln.view_b) for ln in links]) == 1


def _solve(ds, dists, ransac_options: RansacOptions):
    opts = PipelineOptions(ransac=ransac_options)
    problems, reports = build_problems(ds, "test", dists, cameras="unknown", options=opts)
    return problems, optimize_scenes(problems, reports, options=opts)


def test_results_on_a_small_scene_are_unchanged_by_the_pair_cap():
    # 7 views <= max_neighbours + 1: the default cap matches every pair, bit for bit as before.
    ds = make_dataset({1: [1, 2, 3, 4, 5, 6]}, n_views=7, known_cameras=False)
    dists = simulate_distributions(ds, "test", SimulatorConfig.preset("ambiguous"), seed=0)
    (p_all,), (s_all,) = _solve(ds, dists, RansacOptions(max_neighbours=None))
    (p,), (s,) = _solve(ds, dists, RansacOptions())
    assert p.view_groups == p_all.view_groups
    assert [o.detections for o in p.objects] == [o.detections for o in p_all.objects]
    for v in p_all.T_world_cam_init:
        np.testing.assert_array_equal(p.T_world_cam_init[v], p_all.T_world_cam_init[v])
    for o, o_all in zip(s.estimate.objects, s_all.estimate.objects, strict=True):
        assert [x.detection_index for x in o.support] == [x.detection_index for x in o_all.support]
        np.testing.assert_array_equal(o.T_world_obj, o_all.T_world_obj)


def test_a_tight_cap_still_recovers_the_scene():
    # With max_neighbours=2 on 7 views most pairs are never matched; exact distributions must still
    # give the exact cameras (up to the gauge) and the same objects as matching every pair.
    ds = make_dataset({1: [1, 2, 3, 4, 5, 6]}, n_views=7, known_cameras=False)
    gt = make_dataset({1: [1, 2, 3, 4, 5, 6]}, n_views=7)
    dists = simulate_distributions(ds, "test", SimulatorConfig.preset("exact"), seed=0)
    (p_all,), (s_all,) = _solve(ds, dists, RansacOptions(max_neighbours=None))
    (p,), (s,) = _solve(ds, dists, RansacOptions(max_neighbours=2))
    # One group of every view either way (its gauge view, listed first, may differ).
    assert len(p.view_groups) == len(p_all.view_groups) == 1
    assert sorted(p.view_groups[0]) == sorted(p_all.view_groups[0]) == list(range(7))
    T_gt = {v: r.camera.T_world_cam for v, r in gt.scenes[1].images.items()}
    ref = p.view_groups[0][0]
    for v, T in p.T_world_cam_init.items():
        rel = np.linalg.inv(np.linalg.inv(T_gt[ref]) @ T_gt[v]) @ (np.linalg.inv(p.T_world_cam_init[ref]) @ T)
        np.testing.assert_allclose(rel, np.eye(4), atol=1e-6)
    members = sorted(sorted(x.detection_index for x in o.support) for o in s.estimate.objects)
    assert members == sorted(sorted(x.detection_index for x in o.support) for o in s_all.estimate.objects)


def test_a_pair_no_hypothesis_can_link_costs_only_the_screening(monkeypatch):
    # The bound on unknown-camera work (a 5-view scene of disagreeing views took 300 s): a hypothesis
    # whose centre-screened matches name fewer than min_inliers distinct detections on either side is
    # dropped before any exact symmetric distance, so such a pair computes none.
    ds, dets, syms, corners = _scene_detections(2, [1, 2, 3, 4])
    a = [d for d in dets if d.view_id == 0]
    b = [d for d in dets if d.view_id == 1]
    calls = []
    real = ransac.symmetric_distance

    def counting(*args, **kwargs):
        calls.append(len(args[0]))
        return real(*args, **kwargs)

    monkeypatch.setattr(ransac, "symmetric_distance", counting)
    assert ransac.ransac_pair(a, b, syms, corners) is not None and calls  # the scene links
    # View 1's objects moved apart, each by its own 0.5-1.2 m: every hypothesis (one match) still
    # screens in its own match, but never three.
    shifts = {d.index: np.array([0.5 + 0.35 * k, -0.4 * k, 0.3]) for k, d in enumerate(b)}
    far = [
        dataclasses.replace(
            d,
            components=tuple(
                dataclasses.replace(c, T_cam_obj=_translated(c.T_cam_obj, shifts[d.index]))
                for c in d.components
            ),
        )
        for d in b
    ]
    calls.clear()
    assert ransac.ransac_pair(a, far, syms, corners) is None
    assert calls == []  # no exact distance was computed


def _translated(T: np.ndarray, dt: np.ndarray) -> np.ndarray:
    T = T.copy()
    T[:3, 3] += dt
    return T


def test_weighted_rigid_fit_recovers_the_motion_and_ignores_what_weighs_nothing():
    rng = np.random.default_rng(3)
    T = make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    src = rng.normal(size=(12, 3))
    dst = src @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(ransac._weighted_rigid_fit(src, dst, np.ones(12)), T, atol=1e-12)
    dst[0] += 5.0  # a wild point without weight leaves the fit where the others put it
    w = np.ones(12)
    w[0] = 0.0
    np.testing.assert_allclose(ransac._weighted_rigid_fit(src, dst, w), T, atol=1e-12)


def _perturbed(T: np.ndarray, rng: np.random.Generator, rot: float, trans: float) -> np.ndarray:
    return T @ make_pose(so3_exp(rng.normal(scale=rot, size=3)), rng.normal(scale=trans, size=3))


def test_the_refit_to_every_inlier_beats_the_one_match_hypothesis():
    # LO-RANSAC: each detection of view 1 is off by its own ~2 degrees and ~5 mm. A hypothesis is
    # one match's relative pose, so it carries that match's error; the least-squares refit to every
    # inlier averages them. The cap on the gate is lifted so the same inliers are found either way.
    ds, dets, syms, corners = _scene_detections(2, [1, 2, 3, 4, 5, 6])
    gt = make_dataset({1: [1, 2, 3, 4, 5, 6]}, n_views=2)
    rng = np.random.default_rng(0)
    a = [d for d in dets if d.view_id == 0]
    b = [
        dataclasses.replace(
            d,
            components=tuple(
                dataclasses.replace(c, T_cam_obj=_perturbed(c.T_cam_obj, rng, 0.035, 0.005))
                for c in d.components
            ),
        )
        for d in dets
        if d.view_id == 1
    ]
    T_gt = invert_pose(gt.scenes[1].images[0].camera.T_world_cam) @ gt.scenes[1].images[1].camera.T_world_cam

    def error(link) -> float:
        return float(np.linalg.norm(se3_log(invert_pose(T_gt) @ link.T_cama_camb)))

    lifted = dict(max_gate=0.5, gate_sigmas=0.0, threshold=0.5)
    one = ransac.ransac_pair(a, b, syms, corners, RansacOptions(refit_rounds=0, **lifted))
    refit = ransac.ransac_pair(a, b, syms, corners, RansacOptions(**lifted))
    assert one.n_inliers == refit.n_inliers == 6
    assert error(refit) < 0.5 * error(one)
    assert RansacOptions().refit_rounds > 0  # on by default
    for bad in (-1, 1.5, True):
        with pytest.raises(InputError, match="refit_rounds"):
            RansacOptions(refit_rounds=bad)
