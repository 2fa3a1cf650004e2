"""The support policy after the solve: fusing never replaces a view's estimate by a pose its own
distribution rules out (the fusion floor), and RGB-only views triangulate."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from eprogdr.distribution import DetectionDistribution
from eprogdr.errors import InputError
from eprogdr.geometry import invert_pose, make_pose, se3_exp, so3_exp
from eprogdr.simulate import SimulatorConfig, simulate_distributions
from sceneopt.frontend.components import contradicted_by_mode
from sceneopt.frontend.support import SupportPolicy
from sceneopt.outputs.export import scene_to_pose_estimates
from sceneopt.pipeline import PipelineOptions, build_problems, object_geometry, optimize_scenes
from sceneopt.problem import ObjectHypothesis
from tests.sceneopt_fixtures import make_dataset, models

MUG = 6


def _moved(det: DetectionDistribution, M: np.ndarray) -> DetectionDistribution:
    """The detection with its mode and every sample moved by M (model frame): a view that is wrong."""
    d = det.distribution
    return DetectionDistribution(
        det.scene_id,
        det.im_id,
        dataclasses.replace(d, mode=d.mode @ M, samples=(d.samples.astype(np.float64) @ M)),
    )


def _single_rows(dets):
    return sorted(
        (
            d.scene_id,
            d.im_id,
            d.distribution.obj_id,
            round(d.distribution.score, 12),
            d.distribution.mode.tobytes(),
        )
        for d in dets
    )


def _rows(solved):
    return sorted(
        (
            e.scene_id,
            e.im_id,
            e.obj_id,
            round(e.score, 12),
            np.asarray(e.T_cam_obj, dtype=np.float64).tobytes(),
        )
        for s in solved
        for e in scene_to_pose_estimates(s.estimate, s.problem)
    )


def _wrong(v: int) -> np.ndarray:
    """A different, clearly wrong pose offset per view (8 cm and 40-120° apart)."""
    a = 2 * math.pi * v / 5
    return make_pose(
        so3_exp(np.array([0.0, 0.0, 0.7 + 0.4 * v])), 0.08 * np.array([math.cos(a), math.sin(a), 0.3])
    )


def test_one_view_disagreeing_with_four_keeps_its_own_row_and_the_others_the_fused_pose():
    ds = make_dataset({1: [MUG]}, n_views=5)
    dets = simulate_distributions(ds, "test", SimulatorConfig.preset("exact"), seed=0)
    dets[4] = _moved(dets[4], _wrong(4))
    problems, reports = build_problems(ds, "test", dets, cameras="known")
    # Put all five into one object (the association alone leaves the wrong view out), and keep them
    # there (no re-association): the support policy must find the dissent itself.
    p = problems[0]
    (first, *_) = p.objects
    p = dataclasses.replace(
        p, objects=(ObjectHypothesis(MUG, tuple(d.index for d in p.detections), first.T_world_obj_init),)
    )
    (s,) = optimize_scenes([p], reports, options=PipelineOptions(reassociate=False))
    (obj,) = s.estimate.objects
    assert obj.fused and obj.supporting_views == (0, 1, 2, 3) and obj.dissenting_views == (4,)
    assert s.report.dissents == 1 and s.report.fused == 1
    cams = {c.view_id: c.T_world_cam for c in s.estimate.cameras}
    rows = {e.im_id: e for e in scene_to_pose_estimates(s.estimate, s.problem)}
    assert sorted(rows) == [0, 1, 2, 3, 4]
    for v in range(4):
        assert np.allclose(rows[v].T_cam_obj, invert_pose(cams[v]) @ obj.T_world_obj)
        truth = ds.scenes[1].images[v].gt[0].T_cam_obj
        assert np.linalg.norm(rows[v].T_cam_obj[:3, 3] - truth[:3, 3]) < 0.002  # the four agree on the truth
    assert np.array_equal(rows[4].T_cam_obj, dets[4].distribution.mode)
    assert rows[4].score == pytest.approx(0.5 * dets[4].distribution.score)
    assert rows[4].score < rows[0].score
    assert any("views [4] dissent" in n for n in s.estimate.notes)

    # The default pipeline (re-association detaches the wrong view): the same rows, the wrong view at
    # its own score as an object of its own that is not fused.
    problems, reports = build_problems(ds, "test", dets, cameras="known")
    (s,) = optimize_scenes(problems, reports)
    rows = {e.im_id: e for e in scene_to_pose_estimates(s.estimate, s.problem)}
    assert np.array_equal(rows[4].T_cam_obj, dets[4].distribution.mode)
    assert rows[4].score == dets[4].distribution.score
    assert [(u.obj_id, u.n_views) for u in s.report.unfused] == [(MUG, 1)]
    truth = ds.scenes[1].images[0].gt[0].T_cam_obj
    assert np.linalg.norm(rows[0].T_cam_obj[:3, 3] - truth[:3, 3]) < 0.002


@pytest.mark.parametrize("cameras", ["known", "unknown"])
def test_views_that_all_disagree_give_back_exactly_the_single_view_rows(cameras):
    ds = make_dataset({1: [MUG, 5]}, n_views=5)
    dets = simulate_distributions(ds, "test", SimulatorConfig.preset("exact"), seed=0)
    dets = [_moved(d, _wrong(k % 5)) for k, d in enumerate(dets)]
    problems, reports = build_problems(ds, "test", dets, cameras=cameras)
    solved = optimize_scenes(problems, reports)
    assert all(not o.fused for s in solved for o in s.estimate.objects)
    assert _rows(solved) == _single_rows(dets)


def _rgb_only(
    det: DetectionDistribution, depth_error: float, rng: np.random.Generator
) -> DetectionDistribution:
    """An RGB-only view of the truth: the mode ``depth_error`` m off along its ray, a Laplace covariance
    10 cm along the ray (2 mm across), and 95 % of the sample weight 3-8 m down the ray (the broken
    distributions of the fusion-floor work) at a density almost as high as the mode's."""
    d = det.distribution
    T = d.mode
    ray = T[:3, 3] / np.linalg.norm(T[:3, 3])
    mode = T.copy()
    mode[:3, 3] += depth_error * ray
    R = mode[:3, :3]
    C_cam = 0.002**2 * np.eye(3) + (0.10**2 - 0.002**2) * np.outer(ray, ray)
    cov = np.zeros((6, 6))
    cov[:3, :3] = math.radians(2.0) ** 2 * np.eye(3)
    cov[3:, 3:] = R.T @ C_cam @ R
    near = mode[None] @ se3_exp(rng.multivariate_normal(np.zeros(6), cov, size=150))
    far = np.repeat(mode[None], 50, 0)
    far[:, :3, 3] += rng.uniform(3.0, 8.0, 50)[:, None] * ray
    samples = np.concatenate([near, far])
    logw = np.log(np.r_[np.full(150, 0.05 / 150), np.full(50, 0.95 / 50)])
    logd = np.r_[np.zeros(150), np.full(50, -1.5)]
    dist = dataclasses.replace(
        d, mode=mode, covariance=cov, samples=samples, log_weights=logw, log_density=logd
    )
    return DetectionDistribution(det.scene_id, det.im_id, dist)


def test_rgb_only_object_in_five_known_cameras_triangulates_better_than_the_best_view():
    ds = make_dataset({1: [MUG]}, n_views=5)
    exact = simulate_distributions(ds, "test", SimulatorConfig.preset("exact"), seed=0)
    rng = np.random.default_rng(3)
    errors = (0.08, -0.06, 0.10, -0.09, 0.07)
    dets = [_rgb_only(d, e, rng) for d, e in zip(exact, errors, strict=True)]
    syms, corners = object_geometry({MUG: models()[MUG]})
    for d in dets:  # the far samples are the ones the mode contradicts
        far = contradicted_by_mode(
            d.distribution.samples, d.distribution.mode, d.distribution.covariance, corners[MUG], 3.29
        )
        assert far.sum() == 50 and not far[:150].any()
    problems, reports = build_problems(ds, "test", dets, cameras="known")
    (s,) = optimize_scenes(problems, reports)
    (obj,) = s.estimate.objects
    assert obj.fused and obj.supporting_views == (0, 1, 2, 3, 4)
    _, T_gt = ds.world_objects[1][0]
    fused_error = float(np.linalg.norm(obj.T_world_obj[:3, 3] - T_gt[:3, 3]))
    single = []
    for d in dets:
        T_wc = ds.scenes[1].images[d.im_id].camera.T_world_cam
        single.append(float(np.linalg.norm((T_wc @ d.distribution.mode)[:3, 3] - T_gt[:3, 3])))
    assert min(single) == pytest.approx(0.06, abs=1e-9)
    assert fused_error < 0.01 < min(single)


def test_support_policy_options_are_checked():
    with pytest.raises(InputError, match="level"):
        SupportPolicy(level=1.0)
    with pytest.raises(InputError, match="fallback_score_scale"):
        SupportPolicy(fallback_score_scale=0.0)
    assert SupportPolicy().threshold == pytest.approx(22.458, abs=1e-3)
