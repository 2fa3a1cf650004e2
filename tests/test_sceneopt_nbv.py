"""Next best view (``sceneopt.nbv``, ``sceneopt next-view``): candidates, the three terms, the ranking,
the command on a run folder, and bad candidate files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from eprogdr.bop.records import ObjectModel
from eprogdr.errors import InputError
from eprogdr.geometry import invert_pose, make_pose, so3_exp
from sceneopt.nbv import Candidate, default_candidates, next_best_views, rank_views, read_candidates
from sceneopt.nbv.candidates import look_at_up, scene_frame
from sceneopt.nbv.information import covariance_gain, fisher_information, mode_separation, silhouettes
from sceneopt.nbv.visibility import visible_fractions
from sceneopt.problem import MixtureComponent, ObjectHypothesis, SceneDetection, SceneProblem, View
from sceneopt.scene import CameraEstimate, DetectionSupport, ObjectEstimate, SceneEstimate

UP = np.array([0.0, 0.0, 1.0])
K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
W, H = 320, 240


def _model(obj_id: int, mesh: trimesh.Trimesh) -> ObjectModel:
    lo, hi = mesh.bounds
    return ObjectModel(obj_id, mesh, float(np.linalg.norm(hi - lo)), lo, hi - lo, np.zeros((0, 4, 4)))


def _bumped_box() -> trimesh.Trimesh:
    """A 12 x 6 x 4 cm box with a 3 cm bump on top at its +x end: turned 180° about z, the bump
    moves to the -x end (two modes that look alike along x and differ across)."""
    box = trimesh.creation.box((0.12, 0.06, 0.04))
    bump = trimesh.creation.box((0.03, 0.06, 0.03), transform=make_pose(np.eye(3), [0.045, 0, 0.035]))
    return trimesh.util.concatenate([box, bump])


def _camera(eye, target=(0, 0, 0)) -> np.ndarray:
    return look_at_up(np.asarray(eye, dtype=float), np.asarray(target, dtype=float), UP)


def _scene(objects, cameras, supports=None) -> SceneEstimate:
    objs = tuple(
        ObjectEstimate(i, obj_id, T, cov, 1.0, () if supports is None else supports[i])
        for i, (obj_id, T, cov) in enumerate(objects)
    )
    cams = tuple(CameraEstimate(v, T, None) for v, T in enumerate(cameras))
    return SceneEstimate(0, "max-sum", objs, cams, (tuple(range(len(cameras))),))


def _views(n: int) -> tuple[View, ...]:
    return tuple(View(v, K, W, H) for v in range(n))


# ------------------------------------------------------------------------------------- candidates


def test_default_candidates_lie_on_the_band_and_look_at_the_centre():
    rng = np.random.default_rng(0)
    pos = rng.uniform(-0.1, 0.1, (4, 3))
    objects = [(1, make_pose(np.eye(3), p), np.eye(6) * 1e-4) for p in pos]
    centre = pos.mean(axis=0)
    eyes = [
        centre + 0.8 * np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])
        for a, e in [(0.0, 0.3), (1.5, 0.6), (3.0, 0.45)]
    ]
    est = _scene(objects, [_camera(e, centre) for e in eyes])
    c, up, dist, e_lo, e_hi = scene_frame(est, _views(3))
    # up: minus the cameras' mean image y; cameras tilted towards the centre lean it a little.
    assert np.allclose(c, centre) and up @ UP > np.cos(np.deg2rad(20)) and dist == pytest.approx(0.8)
    elev = [np.arcsin((e - centre) @ up / 0.8) for e in eyes]
    assert (e_lo, e_hi) == (pytest.approx(min(elev)), pytest.approx(max(elev)))
    cands = default_candidates(est, _views(3), n=64)
    assert len(cands) == 64
    for cand in cands:
        off = cand.position - centre
        assert np.linalg.norm(off) == pytest.approx(0.8)
        assert np.allclose(cand.direction, -off / np.linalg.norm(off))
        assert e_lo - 1e-9 <= np.arcsin(off @ up / np.linalg.norm(off)) <= e_hi + 1e-9
        R = cand.T_world_cam[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
        assert R[:, 1] @ up < 0 and abs(R[:, 0] @ up) < 1e-9  # image y down, no roll
        assert cand.width == W and np.array_equal(cand.K, K)
    az = np.mod(np.arctan2(*np.array([c.position - centre for c in cands])[:, [1, 0]].T), 2 * np.pi)
    assert np.diff(np.sort(np.r_[az, az.min() + 2 * np.pi])).max() < 0.5  # all around, no gap


# ------------------------------------------------------------------------------------- the terms


def test_a_candidate_behind_an_occluder_sees_less():
    a = trimesh.creation.box((0.06, 0.06, 0.06))
    b = trimesh.creation.box((0.1, 0.1, 0.1))
    T_a, T_b = np.eye(4), make_pose(np.eye(3), [0.25, 0, 0])  # b between a and a camera on +x
    hidden = _camera([1.0, 0, 0.001])
    clear = _camera([0, 1.0, 0.001])
    f_hidden, _ = visible_fractions([a, b], [T_a, T_b], hidden, K, W, H)
    f_clear, _ = visible_fractions([a, b], [T_a, T_b], clear, K, W, H)
    assert f_hidden[0] < 0.05 and f_clear[0] > 0.9 and f_clear[1] > 0.9
    away, _ = visible_fractions([a], [T_a], _camera([1.0, 0, 0.001], [2.0, 0, 0.001]), K, W, H)
    assert away[0] == 0.0  # behind the camera


def test_mode_separation_is_zero_along_the_flip_and_positive_across():
    mesh = _bumped_box()
    modes = np.stack([np.eye(4), make_pose(so3_exp(np.array([0, 0, np.pi])), np.zeros(3))])
    far_K = np.array([[3000.0, 0, 159.5], [0, 3000.0, 119.5], [0, 0, 1]])  # nearly orthographic
    along = silhouettes(mesh, modes, _camera([3.0, 0, 0.001]), far_K, W, H)
    across = silhouettes(mesh, modes, _camera([0, 3.0, 0.001]), far_K, W, H)
    p = np.array([0.5, 0.5])
    assert along.any() and mode_separation(along, p) < 0.05
    assert mode_separation(across, p) > 0.2
    assert mode_separation(across[:1], np.array([1.0])) == 0.0
    # a mode without posterior weighs nothing (rank_views does not render it)
    third = silhouettes(mesh, np.eye(4)[None], _camera([3.0, 3.0, 0.5]), far_K, W, H)
    with_unweighted = np.concatenate([across, third])
    assert mode_separation(with_unweighted, np.array([0.5, 0.5, 0.0])) == mode_separation(across, p)


def test_fisher_term_shrinks_with_distance_and_is_zero_when_unseen():
    corners = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.03, 0.03) for z in (-0.02, 0.02)])
    cov = np.diag([0.05**2] * 3 + [0.01**2] * 3)
    gains = [
        covariance_gain(cov, fisher_information(corners, np.eye(4), _camera([d, 0.2 * d, 0.3 * d]), K))
        for d in (0.4, 0.8, 1.6)
    ]
    assert gains[0] > gains[1] > gains[2] > 0
    behind = fisher_information(corners, np.eye(4), _camera([0.5, 0, 0.1], [1.0, 0, 0.1]), K)
    assert np.array_equal(behind, np.zeros((6, 6))) and covariance_gain(cov, behind) == 0.0
    # Invisible (hidden by another object): the ranking gives it no covariance gain.
    a, b = (
        _model(1, trimesh.creation.box((0.06, 0.06, 0.06))),
        _model(2, trimesh.creation.box((0.2, 0.2, 0.2))),
    )
    est = _scene([(1, np.eye(4), cov), (2, make_pose(np.eye(3), [0.3, 0, 0]), cov)], [_camera([0, 1.0, 0.3])])
    prob = SceneProblem(0, _views(1), (), (), {0: est.cameras[0].T_world_cam}, ((0,),))
    r = rank_views(est, prob, {1: a, 2: b}, [Candidate(_camera([1.2, 0, 0.001]), K, W, H)], k=1)
    t = r.every[0].terms
    assert t[0].visibility < 0.02 and t[0].covariance_gain < 0.05 * t[1].covariance_gain


# ------------------------------------------------------------------------------------- the ranking


def _ambiguous_scene():
    """One bumped box whose two detections give its two modes equal posteriors (cameras on the diagonal)."""
    model = _model(7, _bumped_box())
    T_flip = make_pose(so3_exp(np.array([0, 0, np.pi])), np.zeros(3))
    cams = [_camera([0.6, 0.6, 0.5]), _camera([-0.6, 0.6, 0.5])]
    cov = np.eye(6) * 1e-4
    dets, supports = [], []
    for v, T_wc in enumerate(cams):
        T_cw = invert_pose(T_wc)
        comps = (MixtureComponent(T_cw @ np.eye(4), cov, 0.5), MixtureComponent(T_cw @ T_flip, cov, 0.45))
        dets.append(SceneDetection(v, v, 7, 0.9, comps, 0.05, np.eye(6)))
        supports.append(DetectionSupport(v, v, (0.5, 0.48, 0.02), 0))
    est = _scene([(7, np.eye(4), np.eye(6) * 1e-6)], cams, [tuple(supports)])
    prob = SceneProblem(
        0, _views(2), tuple(dets), (ObjectHypothesis(7, (0, 1), np.eye(4)),), dict(enumerate(cams)), ((0, 1),)
    )
    return est, prob, {7: model}


def test_ranking_prefers_the_view_that_separates_the_modes():
    est, prob, models = _ambiguous_scene()
    along = Candidate(_camera([0.5, 0, 0.02]), K, W, H)
    across = Candidate(_camera([0, 0.5, 0.02]), K, W, H)
    best = next_best_views(est, prob, models, [along, across], k=2)
    assert best[0].index == 1 and "modes apart" in best[0].why
    assert best[0].terms[0].mode_gain > 0.1 > 0.02 > best[1].terms[0].mode_gain
    assert best[1].gain <= best[1].alone + 1e-12  # greedy: conditional on the first view
    ranking = rank_views(est, prob, models, k=3)  # default candidates
    assert len(ranking.best) == 3 and len(ranking.every) == 64
    assert ranking.best[0].terms[0].separation > 0.2


# ------------------------------------------------------------------------------------- files and CLI


def test_candidate_file_reader(tmp_path):
    T = _camera([0.5, 0.2, 0.3]).tolist()
    path = tmp_path / "c.json"
    path.write_text(
        json.dumps(
            [
                T,
                {
                    "T_world_cam": T,
                    "width": 160,
                    "height": 120,
                    "K": [[150, 0, 79.5], [0, 150, 59.5], [0, 0, 1]],
                },
            ]
        )
    )
    a, b = read_candidates(path, Candidate(np.eye(4), K, W, H))
    assert (a.width, b.width) == (W, 160) and np.allclose(a.T_world_cam, T)
    bad = {
        "nan": [[[np.nan] * 4] * 4],
        "rigid": [[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]],
        "empty": [],
        "key": [{"T_world_cam": T, "fov": 1}],
    }
    for name, doc in bad.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(doc).replace("NaN", "NaN"))
        with pytest.raises(InputError, match=f"{name}.json"):
            read_candidates(tmp_path / f"{name}.json", Candidate(np.eye(4), K, W, H))


@pytest.fixture(scope="module")
def run_folder(tiny_multiview_dataset, tmp_path_factory):
    """A run folder as ``sceneopt run`` leaves it (scene.json, distributions.npz), from simulated
    distributions of the tiny dataset's scene 0, and ``run_inputs.json`` naming its images."""
    from eprogdr.bop.dataset import BopDataset
    from eprogdr.distribution import save_distributions
    from eprogdr.simulate import SimulatorConfig, simulate_distributions
    from sceneopt.inputs.images import load_image_set
    from sceneopt.job.fuse import optimize
    from sceneopt.outputs.export import save_scene_json

    scene = tiny_multiview_dataset / "test" / "000000"
    images = load_image_set(scene, decode=False)
    ds = BopDataset(tiny_multiview_dataset)
    dets = simulate_distributions(ds, "test", SimulatorConfig.preset("ambiguous"), seed=0, scene_ids=[0])
    solved = optimize(images.as_dataset(ds.models()), dets, split=images.split)
    out = tmp_path_factory.mktemp("nbv_run")
    save_distributions(out / "distributions.npz", dets)
    save_scene_json(out / "scene.json", [s.estimate for s in solved])
    (out / "run_inputs.json").write_text(json.dumps({"images": str(scene)}))
    return out


def _app():
    from sceneopt.cli import app

    return app


def test_cli_prints_k_rows_and_writes_the_recording(run_folder, tmp_path):
    from rerun.chunk import RrdReader

    rrd = tmp_path / "nv.rrd"
    r = CliRunner().invoke(
        _app(), ["next-view", str(run_folder), "--k", "2", "--rrd", str(rrd), "--n-candidates", "16"]
    )
    assert r.exit_code == 0, r.output
    cells = [line.split("│")[1].strip() for line in r.output.splitlines() if line.startswith("│")]
    assert [c for c in cells if c.isdigit()] == ["1", "2"], r.output
    entities = set(RrdReader(rrd).store().schema().entity_paths())
    assert "/scene_000000/world/next_views/best_1/pinhole" in entities
    assert sum(e.endswith("/pinhole") and "/cand_" in e for e in entities) == 16


def test_cli_bad_inputs_are_one_line(run_folder, tmp_path):
    bad = tmp_path / "c.json"
    bad.write_text("[[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, NaN]]]")
    r = CliRunner().invoke(
        _app(), ["next-view", str(run_folder), "--candidates", str(bad), "--rrd", str(tmp_path / "x.rrd")]
    )
    assert r.exit_code == 2 and "c.json: candidates[0].T_world_cam" in r.output
    assert len(r.output.strip().splitlines()) == 1 and not (tmp_path / "x.rrd").exists()
    r = CliRunner().invoke(_app(), ["next-view", str(tmp_path)])
    assert r.exit_code == 2 and "missing scene.json" in r.output


def test_next_view_on_the_folder_sceneopt_run_wrote(tiny_multiview_dataset, tiny_checkpoints, tmp_path):
    # `sceneopt run` names its images and models in run_inputs.json: next-view needs no more.
    from sceneopt.runner import RunOptions, run

    out = tmp_path / "run"
    run(
        tiny_multiview_dataset / "test" / "000000",
        estimator=tiny_checkpoints["phase2"],
        gt_boxes=True,
        out=out,
        options=RunOptions(num_samples=32, rrd=False),
    )
    r = CliRunner().invoke(_app(), ["next-view", str(out), "--k", "3", "--n-candidates", "16"])
    assert r.exit_code == 0, r.output
    cells = [line.split("│")[1].strip() for line in r.output.splitlines() if line.startswith("│")]
    assert [c for c in cells if c.isdigit()] == ["1", "2", "3"], r.output
    assert (out / "next_views.rrd").is_file()


def test_an_object_is_as_settled_as_its_most_decisive_view():
    # Views that cannot tell two modes apart do not add up to certainty; one clear view settles it.
    from types import SimpleNamespace

    from eprogdr.geometry import make_pose
    from sceneopt.nbv.modes import object_modes
    from sceneopt.problem import MixtureComponent, SceneDetection
    from sceneopt.scene import DetectionSupport, ObjectEstimate

    corners = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.02, 0.02) for z in (-0.01, 0.01)])
    T = make_pose(np.eye(3), [0.0, 0.0, 0.7])
    flip = make_pose(np.diag([-1.0, 1.0, -1.0]), [0.0, 0.0, 0.0])  # not a symmetry below

    def det(i, weights):
        comps = [
            MixtureComponent(P, np.eye(6) * 1e-4, w)
            for P, w in zip((T, T @ flip)[: len(weights)], weights, strict=True)
        ]
        return SceneDetection(i, i, 3, 0.9, tuple(comps), 1e-3, np.eye(6))

    def modes(dets):
        sup = tuple(DetectionSupport(d.index, d.view_id, (1.0,) * len(d.components) + (0.0,)) for d in dets)
        obj = ObjectEstimate(0, 3, T, np.eye(6) * 1e-4, 0.9, sup)
        cams = {d.view_id: np.eye(4) for d in dets}
        return object_modes(obj, SimpleNamespace(detections=dets), cams, np.eye(4)[None], corners, 0.11)

    ambiguous = [det(0, (0.6, 0.4)), det(1, (0.55, 0.45)), det(2, (0.6, 0.4))]
    m = modes(ambiguous)
    assert len(m.poses) == 2 and m.entropy == pytest.approx(-(0.6 * np.log(0.6) + 0.4 * np.log(0.4)))
    settled = modes([*ambiguous, det(3, (1.0,))])
    assert settled.entropy == 0.0
