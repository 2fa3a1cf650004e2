"""iSAM2 incremental scene: after all views it matches the batch solver."""

from __future__ import annotations

import numpy as np
import pytest

from eprogdr.errors import InputError
from eprogdr.geometry import invert_pose, se3_log
from sceneopt.graph.incremental import IncrementalOptions, IncrementalScene
from sceneopt.graph.solver import solve_scene
from sceneopt.toy_problem import toy_scene


def _run(problem, method, use_init: bool):
    inc = IncrementalScene(problem.scene_id, method, problem.symmetries, problem.corners)
    owner = {d: o for o, obj in enumerate(problem.objects) for d in obj.detections}
    estimates = []
    for view in problem.views:
        dets = [d for d in problem.detections if d.view_id == view.view_id]
        init = problem.T_world_cam_init[view.view_id] if use_init else None
        estimates.append(inc.add_view(view, dets, [owner[d.index] for d in dets], T_world_cam_init=init))
    return inc, estimates


def _err(A, B):
    return float(np.abs(se3_log(invert_pose(A) @ B)).max())


@pytest.mark.parametrize("cameras", ["known", "unknown", "partial"])
@pytest.mark.parametrize("method", ["max-sum", "max"])
def test_incremental_after_all_views_matches_batch(cameras, method):
    scene = toy_scene(5, 3, 3, cameras=cameras, measurement_noise=True, seed=2)
    inc, estimates = _run(scene.problem, method, use_init=True)
    batch = solve_scene(scene.problem, method)
    final = estimates[-1]
    # Both converge to the same minimum; iSAM2 relinearises at 1e-6 and stops when poses move
    # < 1e-9, LM at a 1e-10 relative decrease: 1e-6 (rad, m) bounds the difference with margin.
    for a, b in zip(final.objects, batch.objects, strict=True):
        assert a.object_index == b.object_index and _err(a.T_world_obj, b.T_world_obj) < 1e-6
        # iSAM2 keeps Jacobians of variables that moved < 1e-6: covariances agree to 1e-4 relative.
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=0, atol=1e-4 * np.abs(b.covariance).max())
        for sa, sb in zip(a.support, b.support, strict=True):
            np.testing.assert_allclose(sa.component_posteriors, sb.component_posteriors, atol=1e-6)
    for a, b in zip(final.cameras, batch.cameras, strict=True):
        assert a.view_id == b.view_id and _err(a.T_world_cam, b.T_world_cam) < 1e-6
        assert (a.covariance is None) == (b.covariance is None)
    assert np.isclose(final.final_error, batch.final_error, rtol=1e-9)
    # One history step per added view; every estimate covers the views seen so far.
    assert [len(e.cameras) for e in estimates] == [1, 2, 3, 4, 5]
    assert len(final.history) == 5


def test_unknown_cameras_are_initialised_from_known_objects():
    scene = toy_scene(4, 2, 1, cameras="unknown", seed=5)
    _, estimates = _run(scene.problem, "max-sum", use_init=False)
    final = estimates[-1]
    # Noise-free distributions: the gauge camera starts at the identity, so compare relative poses.
    T0 = final.cameras[0].T_world_cam
    for c in final.cameras:
        rel, rel_gt = (
            invert_pose(T0) @ c.T_world_cam,
            invert_pose(scene.T_world_cam[0]) @ scene.T_world_cam[c.view_id],
        )
        assert _err(rel, rel_gt) < 1e-6


def test_incremental_rejects_hybrid_and_bad_views():
    with pytest.raises(InputError, match="method: incremental solving does not take .hybrid."):
        IncrementalScene(method="hybrid")
    scene = toy_scene(3, 1, 1, cameras="unknown")
    p = scene.problem
    inc = IncrementalScene(p.scene_id, options=IncrementalOptions(compute_covariances=False))
    d0 = [d for d in p.detections if d.view_id == 0]
    inc.add_view(p.views[0], d0, [0])
    with pytest.raises(InputError, match="view.view_id: view 0 was already added"):
        inc.add_view(p.views[0], d0, [0])
    d1 = [d for d in p.detections if d.view_id == 1]
    with pytest.raises(InputError, match="T_world_cam_init: view 1 sees no estimated object"):
        inc.add_view(p.views[1], d1, [7])
    with pytest.raises(InputError, match="object_ids: expected one object id per detection"):
        inc.add_view(p.views[2], [d for d in p.detections if d.view_id == 2], [])
