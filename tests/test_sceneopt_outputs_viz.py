"""The scene recording is read back from the .rrd and holds the expected entities and poses."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import rerun as rr
import trimesh
from rerun.chunk import RrdReader

from eprogdr.bop.records import ObjectModel
from eprogdr.distribution import PoseDistribution
from eprogdr.geometry import invert_pose, make_pose, se3_exp
from sceneopt.outputs.viz import (
    TIMELINE,
    VizOptions,
    _scene_eye,
    save_scenes_rrd,
    scene_blueprint,
    scene_root,
    visible_ellipsoid,
)
from sceneopt.problem import MixtureComponent, ObjectHypothesis, SceneDetection, SceneProblem, View
from sceneopt.scene import CameraEstimate, DetectionSupport, ObjectEstimate, SceneEstimate, SolverStep


@pytest.fixture(autouse=True)
def _strict_rerun():
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(False)


def _model() -> ObjectModel:
    mesh = trimesh.creation.box(extents=(0.1, 0.06, 0.04))
    return ObjectModel(
        obj_id=3,
        mesh=mesh,
        diameter=float(np.linalg.norm([0.1, 0.06, 0.04])),
        bbox_min=np.array([-0.05, -0.03, -0.02]),
        bbox_size=np.array([0.1, 0.06, 0.04]),
        symmetries_discrete=np.zeros((0, 4, 4)),
    )


def _scene():
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    T_world_obj = make_pose(np.eye(3), [0.05, -0.02, 0.02])
    T_world_cams = {
        1: se3_exp(np.array([2.2, 0, 0, 0, 0.1, -0.5])),
        2: se3_exp(np.array([2.0, 0.4, 0, 0.1, 0, -0.5])),
    }
    dets = []
    rng = np.random.default_rng(0)
    for i, (vid, T_wc) in enumerate(T_world_cams.items()):
        T_co = invert_pose(T_wc) @ T_world_obj
        samples = T_co @ se3_exp(rng.normal(scale=0.01, size=(8, 6)))
        logw = np.full(8, -np.log(8))
        dist = PoseDistribution(
            obj_id=3,
            score=0.9,
            bbox=[10, 10, 30, 20],
            mode=T_co,
            covariance=np.eye(6) * 1e-4,
            samples=samples,
            log_weights=logw,
            log_density=np.zeros(8),
            cost_at_mode=1.0,
        )
        comp = MixtureComponent(T_cam_obj=T_co, covariance=np.eye(6) * 1e-4, weight=0.95)
        dets.append(
            SceneDetection(
                index=i,
                view_id=vid,
                obj_id=3,
                score=0.9,
                components=(comp,),
                outlier_weight=0.05,
                outlier_covariance=np.eye(6),
                distribution=dist,
            )
        )
    views = tuple(
        View(view_id=v, K=K, width=160, height=120, T_world_cam_prior=T) for v, T in T_world_cams.items()
    )
    problem = SceneProblem(
        scene_id=7,
        views=views,
        detections=tuple(dets),
        objects=(ObjectHypothesis(obj_id=3, detections=(0, 1), T_world_obj_init=T_world_obj),),
        T_world_cam_init=T_world_cams,
        view_groups=((1, 2),),
    )
    T_init = T_world_obj @ se3_exp(np.array([0, 0, 0.1, 0.01, 0, 0]))
    cov = np.diag([1e-4, 1e-4, 1e-4, 4e-6, 1e-6, 9e-6])
    estimate = SceneEstimate(
        scene_id=7,
        method="max-sum",
        objects=(
            ObjectEstimate(
                object_index=0,
                obj_id=3,
                T_world_obj=T_world_obj,
                covariance=cov,
                score=1.8,
                support=(DetectionSupport(0, 1, (0.95, 0.05)), DetectionSupport(1, 2, (0.95, 0.05))),
            ),
        ),
        cameras=tuple(
            CameraEstimate(view_id=v, T_world_cam=T, covariance=None) for v, T in T_world_cams.items()
        ),
        view_groups=((1, 2),),
        history=(
            SolverStep(0, 10.0, (T_init,), tuple(T_world_cams.items())),
            SolverStep(1, 0.5, (T_world_obj,), tuple(T_world_cams.items())),
        ),
        final_error=0.5,
    )
    return problem, estimate, T_init, T_world_obj, T_world_cams


def _column(store, entity: str, component: str) -> list[dict]:
    rows = []
    for chunk in store.stream().filter(content=entity, components=component).to_chunks():
        rows += chunk.to_record_batch().to_pylist()
    return rows


def test_rrd_holds_entities_and_poses(tmp_path):
    problem, estimate, T_init, T_world_obj, T_world_cams = _scene()
    path = save_scenes_rrd(
        tmp_path / "scene.rrd",
        [(problem, estimate)],
        models={3: _model()},
        options=VizOptions(max_samples=5, ellipsoid_min_size=0.0),
    )
    assert path.is_file() and not list(tmp_path.glob(".*tmp*"))
    store = RrdReader(path).store()
    root = f"/{scene_root(7)}/world"
    entities = set(store.schema().entity_paths())
    obj = f"{root}/objects/obj_0000"
    cam1 = f"{root}/cameras/view_000001"
    for e in (
        obj,
        f"{obj}/mesh",
        f"{obj}/covariance",
        f"{obj}/box",
        cam1,
        f"{root}/cameras/view_000002",
        f"{cam1}/detections/det_00000/samples",
        f"{cam1}/detections/det_00000/components",
    ):
        assert e in entities, e

    # Object pose on the solver timeline: the initial state at step 0, the optimized state last.
    rows = sorted(_column(store, obj, "Transform3D:translation"), key=lambda r: r[TIMELINE])
    assert [r[TIMELINE] for r in rows] == [0, 1, 2]
    np.testing.assert_allclose(rows[0]["Transform3D:translation"][0], T_init[:3, 3], atol=1e-6)
    np.testing.assert_allclose(rows[-1]["Transform3D:translation"][0], T_world_obj[:3, 3], atol=1e-6)
    mats = sorted(_column(store, cam1, "Transform3D:mat3x3"), key=lambda r: r[TIMELINE])
    # rerun stores 3x3 matrices column-major.
    R = np.array(mats[-1]["Transform3D:mat3x3"][0]).reshape(3, 3).T
    np.testing.assert_allclose(R, T_world_cams[1][:3, :3], atol=1e-6)

    K = (
        np.array(
            _column(store, f"{cam1}/pinhole", "Pinhole:image_from_camera")[0]["Pinhole:image_from_camera"][0]
        )
        .reshape(3, 3)
        .T
    )
    np.testing.assert_allclose(K, problem.views[0].K)
    # Covariance ellipsoid: 3-sigma half sizes of the translation block (no magnification asked).
    halves = _column(store, f"{obj}/covariance", "Ellipsoids3D:half_sizes")[0]["Ellipsoids3D:half_sizes"][0]
    np.testing.assert_allclose(sorted(halves), [3e-3, 6e-3, 9e-3], rtol=1e-5)
    samples = _column(store, f"{cam1}/detections/det_00000/samples", "Points3D:positions")[0][
        "Points3D:positions"
    ]
    assert len(samples) == 5


def test_view_command_checks_the_recording(tmp_path):
    from typer.testing import CliRunner

    from sceneopt.cli import app

    result = CliRunner().invoke(app, ["view", str(tmp_path / "missing.rrd")])
    assert result.exit_code == 2
    assert "missing.rrd: recording not found" in result.output


def test_rerun_viewer_ships_with_the_sdk():
    import subprocess

    from sceneopt.outputs.viewer import rerun_command

    out = subprocess.run([*rerun_command(), "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and rr.__version__ in out.stdout


def test_recording_layout_blueprint_id_and_ground_truth(tmp_path):
    """Samples/components beside (not under) the pinhole; a blueprint; a fresh id per run; GT;
    the ellipsoid at a stated σ level, magnified (and saying so) when it would be invisible."""
    problem, estimate, _, T_world_obj, _ = _scene()
    tiny = dataclasses.replace(estimate.objects[0], covariance=np.eye(6) * 1e-8)  # 3σ = 0.3 mm
    estimate = dataclasses.replace(estimate, objects=(tiny,))
    gt = {7: [(3, T_world_obj @ make_pose(np.eye(3), [0.0, 0.0, 0.01]))]}
    a = save_scenes_rrd(tmp_path / "a.rrd", [(problem, estimate)], models={3: _model()}, ground_truth=gt)
    b = save_scenes_rrd(tmp_path / "b.rrd", [(problem, estimate)], models={3: _model()})
    ids = [RrdReader(p).recordings()[0].recording_id for p in (a, b)]
    assert ids[0] != ids[1] and "sceneopt" not in ids
    assert RrdReader(a).blueprints(), "the recording carries its blueprint"
    store = RrdReader(a).store()
    entities = set(store.schema().entity_paths())
    root = f"/{scene_root(7)}/world"
    pinholes = {e.rsplit("/", 1)[0] for e in entities if e.endswith("/pinhole")}
    assert pinholes == {f"{root}/cameras/view_000001", f"{root}/cameras/view_000002"}
    # Nothing 3D under a pinhole entity (the viewer would not draw it).
    under = [e for e in entities if "/pinhole/" in e and "detections" in e]
    assert not under
    assert f"{root}/ground_truth/gt_0000/box" in entities
    gt_t = _column(store, f"{root}/ground_truth/gt_0000", "Transform3D:translation")[0]
    np.testing.assert_allclose(gt_t["Transform3D:translation"][0], gt[7][0][1][:3, 3], atol=1e-6)
    cov = _column(store, f"{root}/objects/obj_0000/covariance", "Ellipsoids3D:half_sizes")[0]
    assert max(cov["Ellipsoids3D:half_sizes"][0]) >= 0.01 - 1e-9
    labels = _column(store, f"{root}/objects/obj_0000/covariance", "Ellipsoids3D:labels")[0]
    assert labels["Ellipsoids3D:labels"] == ["3σ translation ×100"]


def test_missing_image_is_a_note(tmp_path):
    problem, estimate, *_ = _scene()
    views = tuple(dataclasses.replace(v, image_path=tmp_path / "gone.png") for v in problem.views)
    notes: list[str] = []
    save_scenes_rrd(tmp_path / "c.rrd", [(dataclasses.replace(problem, views=views), estimate)], notes=notes)
    assert len(notes) == 2 and "gone.png not found" in notes[0]


def test_visible_ellipsoid_states_its_magnification():
    halves, _, mag = visible_ellipsoid(np.eye(3) * 1e-6, sigma=3.0, min_size=0.01)
    assert mag == 10 and np.allclose(halves, 0.03)
    halves, _, mag = visible_ellipsoid(np.eye(3) * 1e-4, sigma=3.0, min_size=0.01)
    assert mag == 1 and np.allclose(halves, 0.03)


def test_blueprint_opens_on_the_solver_timeline_framed_on_the_objects():
    """Poses are logged on the solver timeline only: on any other the scene collapses to the origin.
    The 3D view starts behind and above the first camera (its frustum in view), looking at them."""
    problem, estimate, *_ = _scene()
    assert scene_blueprint([(problem, estimate)]).time_panel.timeline == TIMELINE
    eye = _scene_eye(estimate)
    target = np.mean([o.T_world_obj[:3, 3] for o in estimate.objects], axis=0)
    cam = min(estimate.cameras, key=lambda c: c.view_id).T_world_cam
    from sceneopt.outputs.viz import EYE_BACK, EYE_LIFT

    distance = np.linalg.norm(cam[:3, 3] - target)
    expected = target + EYE_BACK * (cam[:3, 3] - target) - EYE_LIFT * distance * cam[:3, 1]
    position = np.asarray(eye.position.as_arrow_array().to_pylist()[0])
    np.testing.assert_allclose(position, expected, rtol=1e-6)
    # The first camera is in front of the eye (between it and the objects), so its frustum shows.
    assert np.dot(cam[:3, 3] - position, target - position) > 0
    assert np.linalg.norm(position - target) > distance
    np.testing.assert_allclose(eye.look_target.as_arrow_array().to_pylist()[0], target)
    np.testing.assert_allclose(eye.eye_up.as_arrow_array().to_pylist()[0], -cam[:3, 1], atol=1e-7)
    assert _scene_eye(dataclasses.replace(estimate, objects=())) is None


def test_only_the_object_labels_are_drawn(tmp_path):
    """Components, GT boxes, 2D boxes and ellipsoids keep their labels for hover but do not draw
    them (drawn, they buried the objects and the images); the object's label states the σ level."""
    problem, estimate, _, T_world_obj, _ = _scene()
    gt = {7: [(3, T_world_obj)]}
    path = save_scenes_rrd(tmp_path / "l.rrd", [(problem, estimate)], models={3: _model()}, ground_truth=gt)
    store = RrdReader(path).store()
    root = f"/{scene_root(7)}/world"
    hidden = {
        f"{root}/cameras/view_000001/detections/det_00000/components": "Points3D",
        f"{root}/ground_truth/gt_0000/box": "Boxes3D",
        f"{root}/cameras/view_000001/pinhole/boxes": "Boxes2D",
        f"{root}/objects/obj_0000/covariance": "Ellipsoids3D",
    }
    for entity, archetype in hidden.items():
        rows = _column(store, entity, f"{archetype}:show_labels")
        assert rows and rows[0][f"{archetype}:show_labels"] == [False], entity
        assert _column(store, entity, f"{archetype}:labels"), entity
    label = _column(store, f"{root}/objects/obj_0000/box", "Boxes3D:labels")[0]["Boxes3D:labels"][0]
    assert label.endswith("3σ") or "3σ ×" in label
