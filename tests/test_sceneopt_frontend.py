"""Front-end: association (known cameras), RANSAC + spanning tree (unknown), problems, re-association."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from eprogdr.bop.records import Scene
from eprogdr.distribution import DetectionDistribution
from eprogdr.errors import InputError
from eprogdr.geometry import invert_pose, make_pose, se3_log, so3_exp
from eprogdr.simulate import SimulatorConfig, simulate_distributions
from sceneopt.frontend.components import make_detection
from sceneopt.frontend.ransac import RansacOptions, ransac_pair
from sceneopt.frontend.support import SupportPolicy
from sceneopt.frontend.symmetric_distance import symmetric_distance
from sceneopt.pipeline import (
    CameraPrior,
    PipelineOptions,
    build_problems,
    object_geometry,
    optimize_scenes,
)
from tests.sceneopt_fixtures import FakeDataset, make_dataset, make_scene, models, table_objects


def _exact(ds):
    return simulate_distributions(ds, "test", SimulatorConfig.preset("exact"), seed=0)


def _relative_errors(T_est: dict[int, np.ndarray], T_gt: dict[int, np.ndarray], group) -> float:
    """Max |Log(T_gt_rel^-1 T_est_rel)| over the views of a group relative to its first view."""
    ref = group[0]
    worst = 0.0
    for v in group[1:]:
        e = invert_pose(invert_pose(T_gt[ref]) @ T_gt[v]) @ (invert_pose(T_est[ref]) @ T_est[v])
        worst = max(worst, float(np.abs(se3_log(e)).max()))
    return worst


def _matches_gt(ds, sid, estimate, problem) -> list[tuple[int, float]]:
    """For every GT object: (number of estimated objects within 5 mm, smallest distance)."""
    cams = ds.scenes[sid].images
    out = []
    for obj_id, T_gt in ds.world_objects[sid]:
        m = models()[obj_id]
        syms, corners = object_geometry({obj_id: m})
        d = []
        for o in estimate.objects:
            if o.obj_id != obj_id:
                continue
            # Bring the estimate into the GT world frame through the first view's camera.
            ref = estimate.view_groups[o.view_group][0]
            T_cam_ref = {c.view_id: c.T_world_cam for c in estimate.cameras}[ref]
            T = cams[ref].camera.T_world_cam @ invert_pose(T_cam_ref) @ o.T_world_obj
            d.append(float(symmetric_distance(T, T_gt, corners[obj_id], syms[obj_id])[0]))
        d = np.array(d) if d else np.array([np.inf])
        out.append((int(np.sum(d < 0.005)), float(d.min())))
    return out


# ----------------------------------------------------------------------------- known cameras


def test_known_cameras_group_several_instances_of_one_object():
    # Two mugs, two bottles and two boxes, 10 cm apart: each instance must be its own object.
    ds = make_dataset({1: [6, 6, 5, 5, 3, 3]}, n_views=4)
    problems, reports = build_problems(ds, "test", _exact(ds), cameras="known")
    (p,) = problems
    assert len(p.objects) == 6
    assert all(len(o.detections) == 4 for o in p.objects)
    for o in p.objects:
        assert len({p.detections[i].view_id for i in o.detections}) == 4  # one detection per view
        assert len({p.detections[i].obj_id for i in o.detections}) == 1
    (s,) = optimize_scenes(problems, reports)
    assert [n for n, _ in _matches_gt(ds, 1, s.estimate, s.problem)] == [1] * 6


def test_known_cameras_one_clear_view_overrules_four_wrong_top_modes():
    # The mug in 5 views; in 4 of them the handle-on-the-other-side mode is weighted highest (0.7),
    # the fifth sees the handle (one mode). A vote would pick the wrong mode (4 x 0.7 > 4 x 0.3 + 1);
    # the max-mixture likelihood picks the truth, as the exact mixture MAP does.
    ds = make_dataset({1: [6]}, n_views=5)
    dets = _exact(ds)
    out = []
    for k, d in enumerate(dets):
        dist = d.distribution
        if k < 4:
            wrong = dist.mode @ make_pose(so3_exp(np.array([0, 0, math.pi])), np.zeros(3))
            samples = np.concatenate([np.repeat(wrong[None], 90, 0), dist.samples[:38]])
            logw = np.log(np.r_[np.full(90, 0.7 / 90), np.full(38, 0.3 / 38)])
            dist = dataclasses.replace(
                dist, samples=samples, log_weights=logw, log_density=np.zeros(128), mode=wrong
            )
        out.append(DetectionDistribution(d.scene_id, d.im_id, dist))
    problems, reports = build_problems(ds, "test", out, cameras="known")
    (o,) = problems[0].objects
    assert all(len(problems[0].detections[i].components) == 2 for i in o.detections[:4])
    _, T_gt = ds.world_objects[1][0]
    syms, corners = object_geometry({6: models()[6]})
    assert float(symmetric_distance(o.T_world_obj_init, T_gt, corners[6], syms[6])[0]) < 1e-6
    (s,) = optimize_scenes(problems, reports)
    assert _matches_gt(ds, 1, s.estimate, s.problem)[0][1] < 1e-6
    posts = [sup.component_posteriors for sup in s.estimate.objects[0].support]
    assert all(p[1] > 0.99 for p in posts[:4])  # the minor (right) component explains the flipped views


# ----------------------------------------------------------------------------- unknown cameras


def test_ransac_recovers_relative_camera_poses_from_exact_distributions():
    ds = make_dataset({1: [1, 2, 3, 4, 5, 6], 2: [1, 3, 5, 6, 6]}, n_views=5, known_cameras=False)
    problems, reports = build_problems(ds, "test", _exact(ds), cameras="unknown")
    solved = optimize_scenes(problems, reports)
    gt_world = make_dataset({1: [1, 2, 3, 4, 5, 6], 2: [1, 3, 5, 6, 6]}, n_views=5)
    for s in solved:
        assert len(s.estimate.view_groups) == 1
        T_est = {c.view_id: c.T_world_cam for c in s.estimate.cameras}
        T_gt = {v: r.camera.T_world_cam for v, r in gt_world.scenes[s.problem.scene_id].images.items()}
        assert _relative_errors(T_est, T_gt, s.estimate.view_groups[0]) < 1e-6
        # The initialisation alone (RANSAC + spanning tree) is already exact.
        assert _relative_errors(dict(s.problem.T_world_cam_init), T_gt, s.estimate.view_groups[0]) < 1e-6
        assert len(s.estimate.objects) == len(gt_world.world_objects[s.problem.scene_id])


def test_ransac_single_hypothesis_can_win():
    # CosyPose's C++ keeps a hypothesis only if its id > 0; here only one hypothesis exists.
    ds = make_dataset({1: [1]}, n_views=2)
    dets = _exact(ds)
    syms, corners = object_geometry(models())
    a = make_detection(0, 0, dets[0].distribution, syms[1], corners[1])
    b = make_detection(1, 1, dets[1].distribution, syms[1], corners[1])
    link = ransac_pair([a], [b], syms, corners, RansacOptions(min_inliers=1))
    assert link is not None and link.n_inliers == 1
    T_gt = invert_pose(ds.scenes[1].images[0].camera.T_world_cam) @ ds.scenes[1].images[1].camera.T_world_cam
    np.testing.assert_allclose(link.T_cama_camb, T_gt, atol=1e-9)
    assert ransac_pair([a], [b], syms, corners, RansacOptions()) is None  # 3 inliers needed by default


def test_sparse_scene_links_through_camera_priors():
    # One object only: without priors no pair has 3 inliers; with priors one inlier links the pair.
    ds = make_dataset({1: [6]}, n_views=3, known_cameras=False)
    gt = make_dataset({1: [6]}, n_views=3)
    dets = _exact(ds)
    _, reports = build_problems(ds, "test", dets, cameras="unknown")
    assert len(reports[0].view_groups) == 3
    priors = {
        (1, v): CameraPrior(
            r.camera.T_world_cam @ make_pose(np.eye(3), np.array([0.003, 0, 0])),
            np.diag([1e-4] * 3 + [1e-4] * 3),
        )
        for v, r in gt.scenes[1].images.items()
    }
    problems, reports = build_problems(ds, "test", dets, cameras="unknown", camera_priors=priors)
    assert reports[0].view_groups == ((0, 1, 2),) or len(reports[0].view_groups) == 1
    assert reports[0].free_gauge == (False,)
    (s,) = optimize_scenes(problems, reports)
    assert len(s.estimate.objects) == 1 and len(s.estimate.objects[0].support) == 3


def test_disconnected_view_groups_each_get_their_own_gauge_and_are_reported():
    # Views 0, 1 see one table, views 2, 3 another one 5 m away: no shared object.
    objs_a = table_objects([1, 2, 3], seed=1)
    objs_b = table_objects([4, 5, 6], seed=2)
    sa, _ = make_scene(1, objs_a, 2, known_cameras=False, seed=1)
    sb, _ = make_scene(1, objs_b, 2, known_cameras=False, seed=2)
    images = dict(sa.images)
    for v, rec in sb.images.items():
        images[v + 2] = dataclasses.replace(rec, im_id=v + 2)
    ds = FakeDataset({1: Scene("test", 1, images)}, models())
    problems, reports = build_problems(ds, "test", _exact(ds), cameras="unknown")
    (r,) = reports
    assert r.view_groups == ((0, 1), (2, 3)) or sorted(map(sorted, r.view_groups)) == [[0, 1], [2, 3]]
    assert r.free_gauge == (True, True)
    assert any("2 disconnected view groups, each in its own frame" in m for m in r.messages)
    (s,) = optimize_scenes(problems, reports)
    assert len(s.estimate.view_groups) == 2
    assert {o.view_group for o in s.estimate.objects} == {0, 1}


def test_view_without_detections_is_skipped_and_reported():
    ds = make_dataset({1: [1, 3, 5]}, n_views=4)
    dets = [d for d in _exact(ds) if d.im_id != 2]
    for cams in ("known", "unknown"):
        problems, reports = build_problems(ds, "test", dets, cameras=cams)
        assert reports[0].skipped_views == (2,)
        assert [v.view_id for v in problems[0].views] == [0, 1, 3]
        assert "views [2] have no detections; skipped" in reports[0].messages[0]
    (s,) = optimize_scenes(problems, reports)
    assert s.estimate.skipped_views == (2,)


# ----------------------------------------------------------------------------- re-association


def test_reassociation_detaches_a_detection_far_from_its_object():
    ds = make_dataset({1: [1]}, n_views=4)
    dets = _exact(ds)
    # A detection of view 3 moved by 5 cm, but with its source samples next to it: the known-camera
    # grouping is forced to include it by hand, the solve then flags it.
    problems, reports = build_problems(ds, "test", dets, cameras="known")
    p = problems[0]
    shift = make_pose(np.eye(3), np.array([0.0, 0.05, 0.0]))
    d3 = p.detections[3]
    moved = dataclasses.replace(
        d3, components=tuple(dataclasses.replace(c, T_cam_obj=c.T_cam_obj @ shift) for c in d3.components)
    )
    p = dataclasses.replace(p, detections=(*p.detections[:3], moved))
    (s,) = optimize_scenes([p], reports, options=PipelineOptions(support=SupportPolicy(min_views=1)))
    assert s.report.detached == 1
    sizes = sorted(len(o.support) for o in s.estimate.objects)
    assert sizes == [1, 3]
    # The default support policy does not fuse the detached single-view object: its view keeps its
    # own estimate (not dropped), and the report says so.
    (s,) = optimize_scenes([p], reports)
    assert sorted((len(o.support), o.fused) for o in s.estimate.objects) == [(1, False), (3, True)]
    assert [(d.obj_id, d.n_views) for d in s.report.unfused] == [(1, 1)]


# ----------------------------------------------------------------------------- bad input


def test_distribution_for_an_image_the_dataset_lacks():
    ds = make_dataset({1: [1]}, n_views=2)
    d = _exact(ds)[0]
    with pytest.raises(InputError, match=r"dets\.npz: im_id: detection 0: scene_id 1 has no image im_id 7"):
        build_problems(ds, "test", [DetectionDistribution(1, 7, d.distribution)], source="dets.npz")
    with pytest.raises(InputError, match=r"scene_id: detection 0: scene_id 9 is not in split 'test'"):
        build_problems(ds, "test", [DetectionDistribution(9, 0, d.distribution)])


def test_unknown_obj_id():
    ds = make_dataset({1: [1]}, n_views=2)
    d = _exact(ds)[0]
    bad = dataclasses.replace(d.distribution, obj_id=42)
    with pytest.raises(
        InputError, match=r"obj_id: detection 0: unknown obj_id 42; the dataset's models are \[1, 2"
    ):
        build_problems(ds, "test", [DetectionDistribution(1, 0, bad)])


def test_known_cameras_without_camera_poses():
    ds = make_dataset({1: [1, 3]}, n_views=2, known_cameras=False)
    with pytest.raises(
        InputError, match=r"cam_R_w2c: --cameras known needs camera poses, but scene 1 image 0"
    ):
        build_problems(ds, "test", _exact(ds), cameras="known")
    with pytest.raises(InputError, match=r"cameras: expected one of \['known', 'unknown'\], got 'maybe'"):
        build_problems(ds, "test", _exact(ds), cameras="maybe")


def test_partially_known_camera_options_must_come_in_pairs():
    with pytest.raises(InputError, match="camera_prior_sigma: give both"):
        PipelineOptions(camera_prior_sigma_rot=0.01)


def test_known_cameras_as_priors_are_refined():
    ds = make_dataset({1: [1, 2, 3, 4]}, n_views=3)
    opts = PipelineOptions(camera_prior_sigma_rot=0.01, camera_prior_sigma_trans=0.01)
    problems, reports = build_problems(ds, "test", _exact(ds), cameras="known", options=opts)
    assert all(v.prior_covariance is not None for v in problems[0].views)
    (s,) = optimize_scenes(problems, reports, options=opts)
    T_est = {c.view_id: c.T_world_cam for c in s.estimate.cameras}
    for v, rec in ds.scenes[1].images.items():
        assert np.abs(se3_log(invert_pose(rec.camera.T_world_cam) @ T_est[v])).max() < 1e-6


def test_front_end_option_is_checked():
    with pytest.raises(InputError, match="front_end: expected 'all' or 'top', got 'some'"):
        PipelineOptions(front_end="some")


def _brute_force_symmetric_distance(T1, T2, corners, syms):
    """Every corner moved by every symmetry: (N,) distances and S* by direct argmin."""
    d, best = [], []
    for a, b in zip(T1, T2, strict=True):
        p2 = corners @ b[:3, :3].T + b[:3, 3]
        per_s = [(a @ S)[:3, :3] @ corners.T + (a @ S)[:3, 3:] - p2.T for S in syms]  # (3, P) each
        sq = [float(np.mean(np.sum(x * x, axis=0))) for x in per_s]
        k = int(np.argmin(sq))
        best.append(k)
        d.append(float(np.mean(np.linalg.norm(per_s[k], axis=0))))
    return np.array(d), np.array(best)


def _discrete_and_continuous_symmetries(n_continuous: int = 64) -> np.ndarray:
    """A cylinder-like set: rotations about z (with an axis offset) x {identity, flip about x}."""
    offset = np.array([0.01, -0.005, 0.0])
    out = []
    for flip in (np.eye(3), so3_exp(np.array([math.pi, 0.0, 0.0]))):
        for k in range(n_continuous):
            R = so3_exp(np.array([0.0, 0.0, 2 * math.pi * k / n_continuous])) @ flip
            out.append(make_pose(R, offset - R @ offset))
    return np.stack(out)


@pytest.mark.parametrize("obj_id", [1, 3, 4, 5, "discrete+continuous"])
def test_symmetric_distance_matches_a_brute_force_reference(obj_id):
    from eprogdr.geometry import se3_exp

    rng = np.random.default_rng(0 if isinstance(obj_id, str) else obj_id)
    if isinstance(obj_id, str):
        sym = _discrete_and_continuous_symmetries()
        corners = np.array([[x, y, z] for x in (-0.03, 0.04) for y in (-0.02, 0.03) for z in (-0.05, 0.06)])
    else:
        syms, corner_map = object_geometry({obj_id: models()[obj_id]})
        sym, corners = syms[obj_id], corner_map[obj_id]
    T1 = se3_exp(rng.normal(size=(40, 6)))
    near = T1 @ sym[rng.integers(len(sym), size=40)] @ se3_exp(0.05 * rng.normal(size=(40, 6)))
    far = se3_exp(rng.normal(size=(40, 6)))  # unrelated poses: S* far from any tie
    for T2 in (near, far):
        d_ref, s_ref = _brute_force_symmetric_distance(T1, T2, corners, sym)
        d, s = symmetric_distance(T1, T2, corners, sym)
        np.testing.assert_allclose(d, d_ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(s, s_ref)
    # Broadcasting: (5, 1, 4, 4) against (1, 8, 4, 4) -> (5, 8); a single pair -> 0-d.
    d, s = symmetric_distance(T1[:5, None], near[None, :8], corners, sym)
    assert d.shape == s.shape == (5, 8)
    d_ref, s_ref = _brute_force_symmetric_distance(
        np.repeat(T1[:5], 8, axis=0), np.tile(near[:8], (5, 1, 1)), corners, sym
    )
    np.testing.assert_allclose(d.ravel(), d_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(s.ravel(), s_ref)
    d0, s0 = symmetric_distance(T1[0], T1[0] @ sym[-1], corners, sym)
    assert d0.shape == s0.shape == () and float(d0) < 1e-9
