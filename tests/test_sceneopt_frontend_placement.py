"""The floor for unknown cameras: a camera that cannot be placed with consistent support
is not fused, and its view gives back its single-view rows; RANSAC's gate is capped so that broad
distributions cannot vote for a relative camera pose."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from eprogdr.errors import InputError
from eprogdr.geometry import invert_pose, make_pose, so3_exp
from eprogdr.simulate import SimulatorConfig, simulate_distributions
from sceneopt.frontend.placement import confirmed_detections, detach_views, unplaced_views
from sceneopt.frontend.ransac import RansacOptions, match_gates, ransac_pair
from sceneopt.outputs.export import scene_to_pose_estimates
from sceneopt.pipeline import PipelineOptions, build_problems, optimize_scenes
from sceneopt.problem import MixtureComponent
from sceneopt.scene import CameraEstimate
from tests.sceneopt_fixtures import make_dataset
from tests.test_sceneopt_frontend_agreement import _moved, _wrong

OBJECTS = [1, 2, 3, 6]  # four labels seen by every view: 4 one-to-one matches per view pair


def _rows_of_view(solved, view: int):
    return sorted(
        (e.obj_id, round(e.score, 12), np.asarray(e.T_cam_obj, dtype=np.float64).tobytes())
        for s in solved
        for e in scene_to_pose_estimates(s.estimate, s.problem)
        if e.im_id == view
    )


def test_a_view_that_cannot_be_placed_gives_back_its_single_view_rows():
    ds = make_dataset({1: OBJECTS}, n_views=5, known_cameras=False)
    dets = simulate_distributions(ds, "test", SimulatorConfig.preset("exact"), seed=0)
    # View 4's detections are each wrong in its own way (8 cm, 40-160° apart): no relative pose of
    # camera 4 explains three of them at once, so camera 4 has no consistent support.
    wrong = [k for k, d in enumerate(dets) if d.im_id == 4]
    assert len(wrong) == 4
    for j, k in enumerate(wrong):
        dets[k] = _moved(dets[k], _wrong(j))
    problems, reports = build_problems(ds, "test", dets, cameras="unknown")
    (s,) = optimize_scenes(problems, reports)
    assert (4,) in s.estimate.view_groups
    assert sorted(sorted(g) for g in s.estimate.view_groups) == [[0, 1, 2, 3], [4]]
    own = sorted(
        (d.distribution.obj_id, round(d.distribution.score, 12), d.distribution.mode.tobytes())
        for d in dets
        if d.im_id == 4
    )
    assert _rows_of_view([s], 4) == own  # exactly the single-view rows, at their own scores
    fused = [o for o in s.estimate.objects if o.fused]
    assert sorted(o.obj_id for o in fused) == OBJECTS
    assert all(o.supporting_views == (0, 1, 2, 3) for o in fused)


def _solved_unknown(n_views: int = 4):
    ds = make_dataset({1: OBJECTS}, n_views=n_views, known_cameras=False)
    dets = simulate_distributions(ds, "test", SimulatorConfig.preset("exact"), seed=0)
    problems, reports = build_problems(ds, "test", dets, cameras="unknown")
    (s,) = optimize_scenes(problems, reports)
    return s


def test_a_camera_moved_after_the_solve_is_unplaced_and_detached():
    s = _solved_unknown()
    options = RansacOptions()
    assert confirmed_detections(s.problem, s.estimate, options) == {0: 4, 1: 4, 2: 4, 3: 4}
    assert unplaced_views(s.problem, s.estimate, options) == ()
    # Camera 2 moved by 20° and 10 cm: none of its detections lies within the 2 cm gate any more.
    M = make_pose(so3_exp(np.array([0.0, math.radians(20.0), 0.0])), np.array([0.1, 0.0, 0.0]))
    cams = tuple(
        dataclasses.replace(c, T_world_cam=c.T_world_cam @ M) if c.view_id == 2 else c
        for c in s.estimate.cameras
    )
    moved = dataclasses.replace(s.estimate, cameras=cams)
    assert confirmed_detections(s.problem, moved, options)[2] == 0
    assert unplaced_views(s.problem, moved, options) == (2,)
    p = detach_views(s.problem, moved, (2,))
    assert sorted(sorted(g) for g in p.view_groups) == [[0, 1, 3], [2]]
    view_of = {d.index: d.view_id for d in p.detections}
    for o in p.objects:
        views = {view_of[i] for i in o.detections}
        assert views == {2} and len(o.detections) == 1 or 2 not in views
    assert sum(1 for o in p.objects if len(o.detections) == 1) == 4
    np.testing.assert_array_equal(p.T_world_cam_init[2], s.estimate.cameras[2].T_world_cam @ M)
    assert isinstance(s.estimate.cameras[0], CameraEstimate)


def test_known_cameras_are_never_tested():
    ds = make_dataset({1: OBJECTS}, n_views=3)
    dets = simulate_distributions(ds, "test", SimulatorConfig.preset("exact"), seed=0)
    problems, reports = build_problems(ds, "test", dets, cameras="known")
    (s,) = optimize_scenes(problems, reports)
    cams = tuple(
        dataclasses.replace(c, T_world_cam=c.T_world_cam @ make_pose(np.eye(3), [0.5, 0, 0]))
        for c in s.estimate.cameras
    )
    assert unplaced_views(s.problem, dataclasses.replace(s.estimate, cameras=cams), RansacOptions()) == ()


def _broad(det, rms: float):
    """The detection with one component whose covariance makes the RMS corner uncertainty ~rms m."""
    cov = np.diag([math.radians(50.0) ** 2] * 3 + [rms**2] * 3)
    comp = MixtureComponent(det.components[0].T_cam_obj, cov, 1.0)
    return dataclasses.replace(det, components=(comp,))


def test_broad_distributions_cannot_vote_for_a_relative_camera_pose():
    s = _solved_unknown(n_views=2)
    a = [d for d in s.problem.detections if d.view_id == 0]
    b = [d for d in s.problem.detections if d.view_id == 1]
    # View 1's detections each wrong by 8-20 cm in their own way, but each "uncertain" by 0.4 m.
    b = [
        _broad(
            dataclasses.replace(
                d,
                components=(
                    dataclasses.replace(d.components[0], T_cam_obj=d.components[0].T_cam_obj @ _wrong(j)),
                ),
            ),
            0.4,
        )
        for j, d in enumerate(b)
    ]
    a = [_broad(d, 0.4) for d in a]
    syms, corners = s.problem.symmetries, s.problem.corners
    sig = np.array([0.4]), np.array([0.4])
    assert match_gates(*sig, RansacOptions(max_gate=np.inf))[0] == pytest.approx(2.5 * math.sqrt(2) * 0.4)
    assert match_gates(*sig, RansacOptions())[0] == pytest.approx(RansacOptions().max_gate)
    uncapped = ransac_pair(a, b, syms, corners, RansacOptions(max_gate=np.inf))
    assert uncapped is not None and uncapped.n_inliers == 4  # every wrong detection "agrees"
    assert ransac_pair(a, b, syms, corners, RansacOptions()) is None
    # Exact views still link through the cap (their gate is the 2 cm threshold).
    a0 = [d for d in s.problem.detections if d.view_id == 0]
    b0 = [d for d in s.problem.detections if d.view_id == 1]
    link = ransac_pair(a0, b0, syms, corners, RansacOptions())
    assert link is not None and link.n_inliers == 4
    np.testing.assert_allclose(
        link.T_cama_camb,
        invert_pose(s.estimate.cameras[0].T_world_cam) @ s.estimate.cameras[1].T_world_cam,
        atol=1e-6,
    )


def test_max_gate_is_checked():
    with pytest.raises(InputError, match="max_gate"):
        RansacOptions(max_gate=0.01)
    assert PipelineOptions().ransac.max_gate == 0.05
