"""Batch solver: exactness, mode recovery, hybrid vs max-sum, backends, symmetric objects, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from eprogdr.errors import InputError
from eprogdr.geometry import bbox_corners, invert_pose, look_at, make_pose, se3_exp, se3_log, so3_exp
from sceneopt.frontend.symmetric_distance import symmetric_distance
from sceneopt.graph.estimate_report import marginal_covariances
from sceneopt.graph.solver import SceneSolverOptions, solve_scene
from sceneopt.problem import MixtureComponent, ObjectHypothesis, SceneDetection, SceneProblem, View
from sceneopt.toy_problem import toy_scene

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
COV = np.diag([0.02**2] * 3 + [0.01**2] * 3)
OUT_COV = np.diag([np.deg2rad(30) ** 2] * 3 + [0.2**2] * 3)


def _pose_error(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.abs(se3_log(invert_pose(A) @ B)).max())


def _max_errors(scene, est) -> tuple[float, float]:
    eo = max(_pose_error(scene.T_world_obj[o.object_index], o.T_world_obj) for o in est.objects)
    ec = max(_pose_error(scene.T_world_cam[c.view_id], c.T_world_cam) for c in est.cameras)
    return eo, ec


@pytest.mark.parametrize("cameras", ["known", "unknown", "partial"])
@pytest.mark.parametrize(
    "method,backend",
    [
        ("max-sum", "vectorized"),
        ("max-sum", "gtsam"),
        ("max", "vectorized"),
        ("robust-gaussian", "gtsam"),
        ("hybrid", "gtsam"),
    ],
)
def test_noise_free_distributions_recover_ground_truth(cameras, method, backend):
    scene = toy_scene(4, 3, 2 if method == "hybrid" else 1, cameras=cameras, seed=1)
    est = solve_scene(scene.problem, method, SceneSolverOptions(backend=backend))
    eo, ec = _max_errors(scene, est)
    assert eo < 1e-6 and ec < 1e-6
    assert est.method == method and len(est.objects) == 3 and len(est.cameras) == 4
    assert est.history[0].iteration == 0 and len(est.history) >= 2
    assert all(np.isfinite(step.error) for step in est.history)
    for o in est.objects:
        assert o.covariance is not None and np.linalg.eigvalsh(o.covariance).min() > 0
        for s in o.support:
            assert np.isclose(sum(s.component_posteriors), 1.0)
    fixed = {c.view_id for c in est.cameras if c.covariance is None}
    assert fixed == ({0, 1, 2, 3} if cameras == "known" else {0} if cameras == "unknown" else set())


def _two_view_toy(init: str) -> tuple[SceneProblem, np.ndarray]:
    """View A: bimodal, the wrong mode (a 90° flip) weighted 0.6 > the right one (0.35);
    view B: unimodal at the truth. Known cameras."""
    T_wo = make_pose(so3_exp(np.array([0.2, 0.1, -0.3])), np.array([0.05, 0.0, 0.02]))
    cams = [look_at(np.array([1.0, 0, 0.5]), np.zeros(3)), look_at(np.array([0, 1.0, 0.5]), np.zeros(3))]
    flip = make_pose(so3_exp(np.array([np.pi / 2, 0, 0])), np.zeros(3))
    Z = [invert_pose(c) @ T_wo for c in cams]
    det_a = SceneDetection(
        0,
        0,
        1,
        0.9,
        (MixtureComponent(Z[0] @ flip, COV, 0.6), MixtureComponent(Z[0], COV, 0.35)),
        0.05,
        OUT_COV,
    )
    det_b = SceneDetection(1, 1, 1, 0.9, (MixtureComponent(Z[1], COV, 0.95),), 0.05, OUT_COV)
    T_init = {
        "wrong": cams[0] @ Z[0] @ flip,
        "near": T_wo @ se3_exp(np.array([0.05, -0.05, 0.05, 0.02, 0, 0.01])),
    }
    views = tuple(View(i, K, 640, 480, T_world_cam_prior=c) for i, c in enumerate(cams))
    prob = SceneProblem(
        1,
        views,
        (det_a, det_b),
        (ObjectHypothesis(1, (0, 1), T_init[init]),),
        {0: cams[0], 1: cams[1]},
        ((0, 1),),
    )
    return prob, T_wo


@pytest.mark.parametrize("method", ["max-sum", "max", "hybrid"])
def test_two_view_toy_recovers_the_right_mode(method):
    prob, T_wo = _two_view_toy("near")
    est = solve_scene(prob, method)
    obj = est.objects[0]
    assert _pose_error(T_wo, obj.T_world_obj) < 1e-3
    sup = {s.detection_index: s for s in obj.support}
    assert sup[0].selected_component == 1 and sup[0].component_posteriors[1] > 0.99
    assert sup[1].selected_component == 0


def test_hybrid_escapes_an_initialisation_at_the_wrong_mode():
    prob, T_wo = _two_view_toy("wrong")
    assert _pose_error(T_wo, solve_scene(prob, "hybrid").objects[0].T_world_obj) < 1e-3
    # A local mixture started at the wrong mode stays there: this is what the hybrid search buys.
    assert _pose_error(T_wo, solve_scene(prob, "max-sum").objects[0].T_world_obj) > 0.5


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("cameras", ["known", "unknown"])
def test_hybrid_and_max_sum_agree_on_mode_assignments(seed, cameras):
    # Every detection weights a wrong mode (0.4) above the right one (0.15): only the views together
    # can tell which component is right.
    scene = toy_scene(3, 2, 3, cameras=cameras, wrong_weight=0.4, measurement_noise=True, seed=seed)
    hyb = solve_scene(scene.problem, "hybrid")
    ms = solve_scene(scene.problem, "max-sum")
    modes_h = {s.detection_index: s.selected_component for o in hyb.objects for s in o.support}
    modes_m = {
        s.detection_index: int(np.argmax(s.component_posteriors)) for o in ms.objects for s in o.support
    }
    assert modes_h == modes_m
    assert set(modes_h.values()) == {0}
    for a, b in zip(hyb.objects, ms.objects, strict=True):
        assert _pose_error(a.T_world_obj, b.T_world_obj) < 1e-3


@pytest.mark.parametrize("cameras", ["known", "unknown", "partial"])
@pytest.mark.parametrize("method", ["max-sum", "max"])
def test_vectorized_and_gtsam_custom_factor_backends_agree(cameras, method):
    scene = toy_scene(4, 3, 3, cameras=cameras, measurement_noise=True, seed=4)
    a = solve_scene(scene.problem, method, SceneSolverOptions(backend="vectorized"))
    b = solve_scene(scene.problem, method, SceneSolverOptions(backend="gtsam"))
    assert np.isclose(a.final_error, b.final_error, rtol=1e-9)
    for x, y in zip(a.objects + a.cameras, b.objects + b.cameras, strict=True):
        pose = (x.T_world_obj, y.T_world_obj) if hasattr(x, "T_world_obj") else (x.T_world_cam, y.T_world_cam)
        assert _pose_error(*pose) < 1e-8
        if y.covariance is not None:
            np.testing.assert_allclose(x.covariance, y.covariance, rtol=1e-6, atol=1e-12)


def test_symmetric_object_seen_as_different_symmetric_copies_is_fused():
    # A 180°-about-z symmetric box: view 1 reports the flipped copy; with the symmetry set the
    # solver aligns it and every view supports the object as an inlier.
    sym = make_pose(so3_exp(np.array([[0, 0, 0], [0, 0, np.pi]])), np.zeros((2, 3)))
    corners = bbox_corners(np.array([-0.05, -0.03, -0.02]), np.array([0.1, 0.06, 0.04]))
    T_wo = make_pose(so3_exp(np.array([0.1, 0.2, 0.3])), np.zeros(3))
    cams = [look_at(np.array([np.cos(a), np.sin(a), 0.5]), np.zeros(3)) for a in (0.0, 2.0, 4.0)]
    dets = tuple(
        SceneDetection(
            v, v, 5, 0.9, (MixtureComponent(invert_pose(c) @ T_wo @ sym[v % 2], COV, 0.95),), 0.05, OUT_COV
        )
        for v, c in enumerate(cams)
    )
    views = tuple(View(v, K, 640, 480, T_world_cam_prior=c) for v, c in enumerate(cams))
    base = SceneProblem(
        1,
        views,
        dets,
        (ObjectHypothesis(5, (0, 1, 2), T_wo @ se3_exp(np.full(6, 0.02))),),
        dict(enumerate(cams)),
        ((0, 1, 2),),
    )
    prob = dataclasses.replace(base, symmetries={5: sym}, corners={5: corners})
    for method in ("max-sum", "max", "robust-gaussian", "hybrid"):
        est = solve_scene(prob, method)
        d, _ = symmetric_distance(est.objects[0].T_world_obj, T_wo, corners, sym)
        assert d < 1e-6, method
        assert all(s.component_posteriors[0] > 0.99 for s in est.objects[0].support)
    # Without the symmetry set the flipped copy can only be explained by the outlier component.
    post = {s.detection_index: s.component_posteriors for s in solve_scene(base).objects[0].support}
    assert post[1][-1] > 0.99 and post[0][0] > 0.99


def test_history_records_every_iteration_and_outlier_detection_is_flagged():
    scene = toy_scene(
        4, 2, 1, cameras="partial", measurement_noise=True, init_rot=0.01, init_trans=0.01, seed=2
    )
    p = scene.problem
    # Detection 0 is moved 40 cm: a wrong detection that the outlier component must absorb. (The
    # camera priors matter: with a free camera 0 "view 0 is right, the rest moved" fits as well.)
    d0 = p.detections[0]
    moved = dataclasses.replace(
        d0,
        components=(
            dataclasses.replace(
                d0.components[0],
                T_cam_obj=d0.components[0].T_cam_obj @ make_pose(np.eye(3), np.array([0.4, 0, 0])),
            ),
        ),
    )
    prob = dataclasses.replace(p, detections=(moved,) + p.detections[1:])
    est = solve_scene(prob)
    errors = [s.error for s in est.history]
    assert len(errors) >= 3 and all(b <= a for a, b in zip(errors[1:], errors[2:], strict=False))
    post = {s.detection_index: s.component_posteriors for o in est.objects for s in o.support}
    assert post[0][-1] > 0.99 and all(post[i][-1] < 0.01 for i in post if i != 0)
    eo, _ = _max_errors(scene, est)
    assert eo < 0.05


# -- bad input ----------------------------------------------------------------------------------


def _replace_det(prob: SceneProblem, i: int, **kw) -> SceneProblem:
    dets = list(prob.detections)
    dets[i] = dataclasses.replace(dets[i], **kw)
    return dataclasses.replace(prob, detections=tuple(dets))


def test_non_spd_component_covariance_is_rejected():
    prob = toy_scene(3, 2, 2).problem
    bad = np.diag([1.0, 1, 1, 1, 1, -1e-4])
    comps = (dataclasses.replace(prob.detections[3].components[0], covariance=bad),) + prob.detections[
        3
    ].components[1:]
    with pytest.raises(
        InputError, match=r"detections\[3\]\.components\[0\]\.covariance: .*positive definite"
    ):
        solve_scene(_replace_det(prob, 3, components=comps))


def test_nan_component_pose_and_bad_weights_are_rejected():
    prob = toy_scene(3, 2, 1).problem
    T = prob.detections[2].components[0].T_cam_obj.copy()
    T[0, 3] = np.nan
    comps = (dataclasses.replace(prob.detections[2].components[0], T_cam_obj=T),)
    with pytest.raises(InputError, match=r"detections\[2\]\.components\[0\]\.T_cam_obj"):
        solve_scene(_replace_det(prob, 2, components=comps))
    comps = (dataclasses.replace(prob.detections[1].components[0], weight=0.5),)
    with pytest.raises(InputError, match=r"detections\[1\]: component and outlier weights must sum to 1"):
        solve_scene(_replace_det(prob, 1, components=comps))


def test_non_spd_camera_prior_covariance_is_rejected():
    prob = toy_scene(3, 2, 1, cameras="partial").problem
    views = list(prob.views)
    views[1] = dataclasses.replace(views[1], prior_covariance=np.ones((6, 6)))
    with pytest.raises(InputError, match=r"views\[1\]\.prior_covariance: .*positive definite"):
        solve_scene(dataclasses.replace(prob, views=tuple(views)))


def test_hybrid_refuses_too_many_joint_modes():
    prob = toy_scene(6, 1, 4).problem  # 5 components (4 + outlier) in 6 views: 5^6 = 15625 modes
    with pytest.raises(InputError, match=r"method: object 0 \(obj_id 1\): .* 15625 joint modes .*limit 1000"):
        solve_scene(prob, "hybrid", SceneSolverOptions(max_hybrid_modes=1000))


def test_bad_method_options_and_references_are_rejected():
    prob = toy_scene(3, 2, 1, cameras="unknown").problem
    with pytest.raises(InputError, match=r"method: expected one of \['max-sum', 'max', .*got 'sum'"):
        solve_scene(prob, "sum")
    with pytest.raises(InputError, match="backend"):
        SceneSolverOptions(backend="cuda")
    with pytest.raises(InputError, match=r"T_world_cam_init: view 2 has neither"):
        solve_scene(dataclasses.replace(prob, T_world_cam_init={0: np.eye(4), 1: np.eye(4)}))
    objs = (dataclasses.replace(prob.objects[0], detections=(0, 99)),) + prob.objects[1:]
    with pytest.raises(InputError, match=r"objects\[0\]\.detections: refers to unknown detection 99"):
        solve_scene(dataclasses.replace(prob, objects=objs))
    objs = (prob.objects[0], dataclasses.replace(prob.objects[1], detections=prob.objects[0].detections[:1]))
    with pytest.raises(
        InputError, match=r"objects\[1\]\.detections: detection 0 already belongs to objects\[0\]"
    ):
        solve_scene(dataclasses.replace(prob, objects=objs))


def test_marginals_failure_gives_none_and_a_reason():
    def failing():
        raise RuntimeError("indeterminant linear system")

    covs, notes = marginal_covariances(failing, [1, 2])
    assert covs == {1: None, 2: None} and "indeterminant" in notes[0]


def test_problem_without_objects_returns_an_empty_scene():
    prob = dataclasses.replace(toy_scene(3, 1, 1, cameras="known").problem, objects=())
    est = solve_scene(prob, "max-sum")
    assert est.objects == () and len(est.cameras) == 3 and "nothing to optimize" in est.notes[0]


@pytest.mark.parametrize("n_cams,n_objs", [(5, 2), (2, 5)])
def test_schur_marginals_equal_the_dense_inverse(n_cams, n_objs):
    from sceneopt.graph.levenberg_marquardt import SchurMarginals, bipartite_system

    rng = np.random.default_rng(n_cams)
    cam = np.repeat(np.arange(n_cams), n_objs)
    obj = np.tile(np.arange(n_objs), n_cams)
    cam[0] = -1  # one factor to a fixed camera
    J, r = rng.normal(size=(len(cam), 7, 12)), rng.normal(size=(len(cam), 7))
    system = bipartite_system(n_cams, n_objs, cam, obj, J, r)
    H = np.zeros((6 * (n_cams + n_objs),) * 2)
    for n in range(len(cam)):
        cols = ([] if cam[n] < 0 else list(range(6 * cam[n], 6 * cam[n] + 6))) + list(
            range(6 * (n_cams + obj[n]), 6 * (n_cams + obj[n]) + 6)
        )
        Jn = J[n] if cam[n] >= 0 else J[n][:, 6:]
        H[np.ix_(cols, cols)] += Jn.T @ Jn
    cov = np.linalg.inv(H)
    m = SchurMarginals(system, list(range(100, 100 + n_cams + n_objs)))
    for i in range(n_cams + n_objs):
        np.testing.assert_allclose(
            m.marginalCovariance(100 + i), cov[6 * i : 6 * i + 6, 6 * i : 6 * i + 6], rtol=1e-8, atol=1e-12
        )
    singular = dataclasses.replace(system, Da=np.zeros_like(system.Da), W=np.zeros_like(system.W))
    with pytest.raises(RuntimeError, match="singular Gauss–Newton system"):
        SchurMarginals(singular, list(range(n_cams + n_objs)))


def test_a_gtsam_failure_in_the_hybrid_search_is_a_note_on_that_object_not_a_crash(monkeypatch):
    # RGB-only components made gtsam raise IndeterminateSystem inside the hybrid mode search and ended
    # the run; now that object keeps its top components and current pose, with a note.
    import sceneopt.graph.solver as solver

    scene = toy_scene(3, 2, 2, cameras="known", seed=1)
    real = solver.hybrid_object_modes
    calls = []

    def fail_on_first_object(mixes, cams, T, name, *args):
        calls.append(name)
        if len(calls) == 1:
            raise RuntimeError("Indeterminant linear system detected while working near variable 7")
        return real(mixes, cams, T, name, *args)

    monkeypatch.setattr(solver, "hybrid_object_modes", fail_on_first_object)
    est = solve_scene(scene.problem, "hybrid")
    assert len(est.objects) == 2
    said = [n for n in est.notes if "hybrid mode search failed" in n]
    assert len(said) >= 1 and calls[0].split(" (")[0] in said[0] and "Indeterminant" in said[0]
    failed = int(calls[0].split()[1])
    top = [s.selected_component for s in est.objects[failed].support]
    assert top == [0] * len(top)  # the toy's top components are the right ones
    eo, _ = _max_errors(scene, est)
    assert eo < 1e-3


def test_a_gtsam_failure_in_the_refinement_keeps_the_last_good_iterate(monkeypatch):
    import gtsam

    import sceneopt.graph.solver as solver

    scene = toy_scene(3, 2, 1, cameras="unknown", measurement_noise=True, seed=2)
    Real = gtsam.LevenbergMarquardtOptimizer

    class FailsOnSecondIteration:
        def __init__(self, *args):
            self._opt, self._n = Real(*args), 0

        def iterate(self):
            self._n += 1
            if self._n == 2:
                raise RuntimeError("Indeterminant linear system detected")
            return self._opt.iterate()

        def __getattr__(self, name):
            return getattr(self._opt, name)

    monkeypatch.setattr(solver.gtsam, "LevenbergMarquardtOptimizer", FailsOnSecondIteration)
    est = solve_scene(scene.problem, "hybrid", SceneSolverOptions(backend="gtsam"))
    assert any("solve stopped at iteration 2" in n for n in est.notes), est.notes
    assert len(est.objects) == 2 and all(np.isfinite(o.T_world_obj).all() for o in est.objects)
