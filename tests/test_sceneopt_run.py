"""``sceneopt run``: images to an optimized scene (tiny checkpoints, ground-truth or file boxes), its run
folder, the scores side by side, and one test per kind of bad input (message checked, nothing that
looks finished left behind)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader
from typer.testing import CliRunner

from eprogdr.bop.detections import Detection, read_detections_json, write_detections_json
from eprogdr.bop.results import read_results_csv
from eprogdr.distribution import load_distributions
from sceneopt.cli import app
from sceneopt.outputs.run_folder import MANIFEST
from sceneopt.runner import RUN_OUTPUTS
from tests.test_sceneopt_inputs import plain_folder

runner = CliRunner()


@pytest.fixture(scope="module")
def scene_dir(tiny_multiview_dataset):
    return tiny_multiview_dataset / "test" / "000000"


@pytest.fixture(scope="module")
def ckpt(tiny_checkpoints):
    return str(tiny_checkpoints["phase2"])


class _Flat:
    """A CLI result whose output has its line wrapping undone (rich wraps at 80 columns)."""

    def __init__(self, r):
        self.exit_code = r.exit_code
        self.output = " ".join(r.output.split())


def _run(*args):
    return _Flat(runner.invoke(app, ["run", *map(str, args), "--samples", "32"]))


def _looks_finished(out) -> bool:
    return (out / MANIFEST).exists() or any((out / n).exists() for n in RUN_OUTPUTS)


@pytest.fixture(scope="module")
def gt_run(scene_dir, ckpt, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    r = _run(scene_dir, "--estimator", ckpt, "--gt-boxes", "--out", out)
    assert r.exit_code == 0, r.output
    return out, r.output


def test_run_writes_the_run_folder_and_scores_side_by_side(gt_run, scene_dir):
    out, output = gt_run
    manifest = json.loads((out / MANIFEST).read_text())
    assert sorted(manifest["files"]) == sorted(RUN_OUTPUTS)
    assert not (out / ".sceneopt-run").exists()
    dets = read_detections_json(out / "detections.json")
    dists = load_distributions(out / "distributions.npz")
    single = read_results_csv(out / "single_view_results.csv")
    assert len(dets) >= len(dists) == len(single) > 0
    assert {(d.scene_id, d.im_id) for d in dists} <= {(0, i) for i in range(3)}
    assert read_results_csv(out / "results.csv")
    scores = json.loads((out / "scores.json").read_text())
    assert set(scores) == {"single-view", "multi-view"}
    assert "single-view vs multi-view" in output and "AR_MSSD" in output
    for stage in ("detect", "estimate", "optimize", "score", "write"):
        assert stage in output
    assert "sceneopt view" in output


def test_run_recording_holds_images_boxes_samples_and_meshes(gt_run):
    out, _ = gt_run
    entities = set(RrdReader(out / "scene.rrd").store().schema().entity_paths())
    cam = "/scene_000000/world/cameras/view_000000"
    assert f"{cam}/pinhole/image" in entities and f"{cam}/pinhole/boxes" in entities
    assert any(e.startswith(f"{cam}/detections/") and e.endswith("/samples") for e in entities)
    assert any(e.startswith("/scene_000000/world/objects/") and e.endswith("/mesh") for e in entities)


def test_plain_folder_with_a_detections_file_and_unknown_cameras(scene_dir, ckpt, tmp_path, gt_run):
    root = plain_folder(scene_dir, tmp_path / "imgs", poses=False)
    dets = read_detections_json(gt_run[0] / "detections.json")  # scene 0, im_ids 0..2: the same images
    write_detections_json(tmp_path / "dets.json", dets)
    out = tmp_path / "out"
    r = _run(
        root,
        "--models",
        scene_dir.parent.parent / "models",
        "--estimator",
        ckpt,
        "--detections",
        tmp_path / "dets.json",
        "--out",
        out,
        "--min-views",
        "1",
    )
    assert r.exit_code == 0, r.output
    assert "cameras unknown" in r.output and (out / MANIFEST).is_file()
    assert not (out / "scores.json").exists()  # no ground truth in a plain folder
    assert "scoring" not in r.output  # and no scoring stage to show
    # Without ground truth the run still says what it found: one row per object, where, seen by whom.
    from sceneopt.outputs.export import load_scene_json

    (scene,) = load_scene_json(out / "scene.json")
    assert "objects" in r.output and "x, y, z (m)" in r.output
    for o in scene.objects:
        t = o.T_world_obj[:3, 3]
        assert f"{t[0]:+.3f}, {t[1]:+.3f}, {t[2]:+.3f}" in r.output


def test_python_api_runs_without_an_output_folder(scene_dir, ckpt):
    import sceneopt
    from sceneopt.runner import RunOptions

    result = sceneopt.run(scene_dir, estimator=ckpt, gt_boxes=True, options=RunOptions(num_samples=32))
    assert result.out is None and result.files == () and result.cameras == "known"
    assert result.scores is not None and len(result.single_view) == len(result.distributions)
    assert set(result.seconds) == {"load", "detect", "estimate", "optimize", "score", "write"}


# ------------------------------------------------------------------------------------- bad input


def test_empty_image_folder(tmp_path, ckpt):
    (tmp_path / "empty").mkdir()
    r = _run(
        tmp_path / "empty", "--models", "demo", "--estimator", ckpt, "--gt-boxes", "--out", tmp_path / "o"
    )
    assert r.exit_code == 2
    assert "empty: IMAGES: no images" in r.output
    assert not (tmp_path / "o").exists()


def test_image_without_cameras_entry(scene_dir, ckpt, tmp_path):
    root = plain_folder(scene_dir, tmp_path / "imgs")
    shutil.copy(root / "view_0.png", root / "new.png")
    r = _run(root, "--models", "demo", "--estimator", ckpt, "--gt-boxes", "--out", tmp_path / "o")
    assert r.exit_code == 2 and "cameras.json: images.new.png: image new.png has no entry" in r.output
    assert not (tmp_path / "o").exists()


def test_corrupt_image(scene_dir, ckpt, tmp_path):
    copy = tmp_path / "ds" / "test" / "000000"
    shutil.copytree(scene_dir, copy)
    shutil.copytree(scene_dir.parent.parent / "models", tmp_path / "ds" / "models")
    png = copy / "rgb" / "000001.png"
    png.write_bytes(png.read_bytes()[:500])
    r = _run(copy, "--estimator", ckpt, "--gt-boxes", "--out", tmp_path / "o")
    assert r.exit_code == 2 and "000001.png: cannot decode the image" in r.output
    assert not (tmp_path / "o").exists()


def test_checkpoint_for_other_objects(scene_dir, ckpt, tmp_path):
    # The tiny checkpoint knows objects 1, 3, 5, 6; the built-in demo models are 1-6.
    r = _run(scene_dir, "--models", "demo", "--estimator", ckpt, "--gt-boxes", "--out", tmp_path / "o")
    assert r.exit_code == 2
    assert (
        "--models: the checkpoint was trained for objects [1, 3, 5, 6], the models are [1, 2, 3, 4, 5, 6]"
        in (r.output)
    )
    assert not (tmp_path / "o").exists()


def test_detections_for_an_unknown_object(scene_dir, ckpt, tmp_path):
    write_detections_json(tmp_path / "d.json", [Detection(0, 0, 77, (10, 10, 30, 30), 0.9)])
    r = _run(scene_dir, "--estimator", ckpt, "--detections", tmp_path / "d.json", "--out", tmp_path / "o")
    assert r.exit_code == 2
    assert "d.json: obj_id: 0/0, detection 0: obj_id 77 is not among the models [1, 3, 5, 6]" in (r.output)
    assert not (tmp_path / "o").exists()


def test_detections_of_other_scenes_are_left_alone(scene_dir, ckpt, tmp_path):
    write_detections_json(tmp_path / "d.json", [Detection(5, 0, 1, (10, 10, 30, 30), 0.9)])
    r = _run(scene_dir, "--estimator", ckpt, "--detections", tmp_path / "d.json", "--out", tmp_path / "o")
    assert (
        r.exit_code == 2 and "d.json: scene_id: no detection of scene 0 (the file has scenes [5])" in r.output
    )
    boxes = [Detection(0, 0, 1, (10, 10, 30, 30), 0.9), Detection(5, 0, 77, (10, 10, 30, 30), 0.9)]
    write_detections_json(tmp_path / "d.json", boxes)
    r = _run(scene_dir, "--estimator", ckpt, "--detections", tmp_path / "d.json", "--out", tmp_path / "o")
    assert r.exit_code == 0, r.output
    assert len(read_detections_json(tmp_path / "o" / "detections.json")) == 1


def test_detections_for_an_image_the_set_lacks(scene_dir, ckpt, tmp_path):
    write_detections_json(tmp_path / "d.json", [Detection(0, 9, 1, (10, 10, 30, 30), 0.9)])
    r = _run(scene_dir, "--estimator", ckpt, "--detections", tmp_path / "d.json", "--out", tmp_path / "o")
    assert r.exit_code == 2 and "0/9, detection 0: no such image" in r.output


def test_existing_output_folder_needs_overwrite(gt_run, scene_dir, ckpt):
    out, _ = gt_run
    before = (out / MANIFEST).read_text()
    r = _run(scene_dir, "--estimator", ckpt, "--gt-boxes", "--out", out)
    assert r.exit_code == 2 and "is a folder that is not empty; pass --overwrite" in r.output
    assert (out / MANIFEST).read_text() == before
    r = _run(scene_dir, "--estimator", ckpt, "--gt-boxes", "--out", out, "--overwrite")
    assert r.exit_code == 0, r.output


def test_missing_detector_or_its_checkpoint(scene_dir, ckpt, tmp_path):
    r = _run(scene_dir, "--estimator", ckpt, "--detector", tmp_path / "none.pt", "--out", tmp_path / "o")
    assert r.exit_code == 2 and "--detector: " in r.output
    assert "detector checkpoint not found" in r.output or "not in this installation" in r.output
    r = _run(scene_dir, "--estimator", ckpt, "--out", tmp_path / "o")
    assert r.exit_code == 2 and "give exactly one of --detector, --detections and --gt-boxes" in r.output


def test_ctrl_c_leaves_an_unfinished_run_that_resumes(scene_dir, ckpt, tmp_path, monkeypatch):
    import sceneopt.runner as runner_mod

    real = runner_mod.optimize

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner_mod, "optimize", interrupted)
    out = tmp_path / "o"
    r = _run(scene_dir, "--estimator", ckpt, "--gt-boxes", "--out", out)
    assert r.exit_code == 130
    assert "interrupted: " in r.output and "holds an unfinished run (no sceneopt_run.json)" in r.output
    assert not _looks_finished(out)
    assert (out / ".sceneopt-run" / "estimate.meta.json").is_file()  # the distributions were kept

    # Started again with the same inputs, it goes on from the kept distributions (never re-estimates).
    def no_estimate(*a, **k):
        raise AssertionError("estimated again")

    monkeypatch.setattr(runner_mod, "optimize", real)
    monkeypatch.setattr(runner_mod, "estimate_images", no_estimate)
    r = _run(scene_dir, "--estimator", ckpt, "--gt-boxes", "--out", out)
    assert r.exit_code == 0, r.output
    assert (out / MANIFEST).is_file() and not (out / ".sceneopt-run").exists()


def test_recording_is_strict_rerun_clean(gt_run, scene_dir, ckpt, tmp_path):
    # The boxes and the other archetypes are valid in rerun's strict mode.
    rr.set_strict_mode(True)
    try:
        r = _run(scene_dir, "--estimator", ckpt, "--gt-boxes", "--out", tmp_path / "o", "--min-views", "1")
    finally:
        rr.set_strict_mode(False)
    assert r.exit_code == 0, r.output
    assert np.isfinite(
        json.loads((tmp_path / "o" / "scores.json").read_text())["multi-view"]["bop19_average_recall"]
    )


def test_the_built_in_detector_path(scene_dir, ckpt, tiny_train_dataset, tmp_path):
    from eprogdr.detector.config import load_detector_config
    from eprogdr.detector.trainer import train_detector

    repo = Path(__file__).resolve().parents[1]
    cfg = load_detector_config(repo / "configs" / "detector_tiny.yaml")
    train_detector(cfg, tiny_train_dataset, tmp_path / "det")
    out = tmp_path / "o"
    r = _run(scene_dir, "--estimator", ckpt, "--detector", tmp_path / "det" / "best.pt", "--out", out)
    assert r.exit_code == 0, r.output
    assert "3 images, " in r.output and (out / MANIFEST).is_file()
    assert read_detections_json(out / "detections.json") is not None


@pytest.mark.parametrize("cameras", ["known", "unknown"])
def test_camera_uncertainty_makes_priors(scene_dir, ckpt, tmp_path, gt_run, cameras):
    import sceneopt
    from sceneopt.runner import RunOptions

    root = plain_folder(scene_dir, tmp_path / "imgs", sigma=True)
    dets = read_detections_json(gt_run[0] / "detections.json")
    result = sceneopt.run(
        root,
        models=scene_dir.parent.parent / "models",
        estimator=ckpt,
        detections=dets,
        options=RunOptions(cameras=cameras, num_samples=32, min_views=1),
    )
    (solved,) = result.solved
    by_view = {v.view_id: v for v in solved.problem.views}
    if cameras == "known":  # fixed poses became priors with the given covariance: the solver refines them
        assert all(v.prior_covariance is not None for v in by_view.values())
        np.testing.assert_allclose(np.diag(by_view[0].prior_covariance)[3:], [0.005**2] * 3)
    else:  # every view gives a pose and an uncertainty: they anchor the views as camera priors
        assert all(v.T_world_cam_prior is not None for v in by_view.values())


def _one_scene_copy(dataset: Path, dst: Path) -> Path:
    """The dataset with scene 0 of its test split only (its targets filtered to match)."""
    for sub in ("models", "models_eval"):
        shutil.copytree(dataset / sub, dst / sub)
    shutil.copytree(dataset / "test" / "000000", dst / "test" / "000000")
    shutil.copy(dataset / "camera.json", dst / "camera.json")
    targets = json.loads((dataset / "test_targets_bop19.json").read_text())
    (dst / "test_targets_bop19.json").write_text(json.dumps([t for t in targets if t["scene_id"] == 0]))
    return dst


def test_run_scores_equal_eprogdr_eval_on_the_same_rows_whatever_the_models(
    tiny_multiview_dataset, ckpt, tmp_path
):
    # With raw meshes (what --models demo gives: the box has 8 vertices) the run scored
    # ADD(-S) against them; every scoring path must use the same evaluation models.
    from eprogdr.cli import app as eprogdr_app
    from eprogdr.synth.objects import demo_objects
    from sceneopt.runner import RunOptions, run
    from tests.synth_fixtures import TINY_OBJECT_IDS

    data = _one_scene_copy(tiny_multiview_dataset, tmp_path / "data")
    raw = {m.obj_id: m for m in demo_objects() if m.obj_id in TINY_OBJECT_IDS}
    assert len(raw[3].mesh.vertices) == 8  # the box: why raw meshes cannot be scored against
    out = tmp_path / "out"
    run(
        data / "test" / "000000",
        models=raw,
        estimator=ckpt,
        gt_boxes=True,
        out=out,
        options=RunOptions(num_samples=32, min_views=1, rrd=False),
    )
    scores = json.loads((out / "scores.json").read_text())
    for name, rows in (("single-view", "single_view_results.csv"), ("multi-view", "results.csv")):
        r = runner.invoke(
            eprogdr_app,
            [
                "eval",
                "--dataset",
                str(data),
                "--results",
                str(out / rows),
                "--out",
                str(tmp_path / f"{name}.json"),
            ],
        )
        assert r.exit_code == 0, r.output
        theirs = json.loads((tmp_path / f"{name}.json").read_text())
        for key in (
            "bop19_average_recall",
            "bop19_average_recall_mssd",
            "bop19_average_recall_mspd",
            "add_s_0.1d",
        ):
            assert scores[name][key] == pytest.approx(theirs[key], abs=1e-9), (name, key)


@pytest.mark.parametrize("change", ["depth", "mesh"])
def test_a_resume_never_reuses_results_of_inputs_that_changed(
    tiny_multiview_dataset, ckpt, tmp_path, monkeypatch, change
):
    # Stopped after its estimate stage, the depth images (or a mesh) then changed: the same
    # command must not hand back the old distributions. Every file a stage reads is fingerprinted.
    import cv2

    import sceneopt.runner as runner_mod

    data = _one_scene_copy(tiny_multiview_dataset, tmp_path / "data")
    scene = data / "test" / "000000"

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner_mod, "optimize", interrupted)
    out = tmp_path / "o"
    assert _run(scene, "--estimator", ckpt, "--gt-boxes", "--out", out).exit_code == 130
    assert (out / ".sceneopt-run" / "estimate.meta.json").is_file()
    monkeypatch.undo()
    if change == "depth":
        for f in sorted((scene / "depth").iterdir()):
            depth = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(f), depth // 10)
    else:
        import trimesh

        mesh = data / "models" / "obj_000001.ply"  # the same surface, written as ASCII: other bytes
        mesh.write_bytes(trimesh.load(mesh, process=False).export(file_type="ply", encoding="ascii"))
    r = _run(scene, "--estimator", ckpt, "--gt-boxes", "--out", out)
    assert r.exit_code == 2 and "holds an unfinished run of other inputs or options" in r.output, r.output
    r = _run(scene, "--estimator", ckpt, "--gt-boxes", "--out", out, "--overwrite")
    assert r.exit_code == 0, r.output


def _along_the_ray(depths, weights=None):
    from eprogdr.distribution import DetectionDistribution, PoseDistribution
    from eprogdr.geometry import make_pose

    k = len(depths)
    w = np.full(k, 1.0 / k) if weights is None else np.asarray(weights, dtype=float) / np.sum(weights)
    samples = np.stack([make_pose(np.eye(3), [0.0, 0.0, z]) for z in depths])
    dist = PoseDistribution(
        2,
        0.9,
        [1, 2, 30, 40],
        make_pose(np.eye(3), [0.0, 0.0, 0.7]),
        np.eye(6) * 1e-4,
        samples,
        np.log(w),
        np.zeros(k),
        1.0,
    )
    return DetectionDistribution(0, 0, dist)


def test_depth_spread_is_the_weighted_90_percent_interval():
    from sceneopt.job.estimate import depth_spread

    assert depth_spread([]) is None
    narrow = _along_the_ray(np.linspace(0.69, 0.71, 101))
    broad = _along_the_ray(np.linspace(0.5, 4.5, 101))
    width, depth = depth_spread([broad])
    assert width == pytest.approx(0.9 * 4.0, rel=0.02) and depth == pytest.approx(0.7)
    assert depth_spread([narrow])[0] == pytest.approx(0.9 * 0.02, rel=0.05)
    # The weights count: all the mass near 1 m is a narrow interval, whatever the far samples.
    w = np.where(np.abs(np.linspace(0.5, 4.5, 101) - 1.0) < 0.05, 1.0, 1e-9)
    assert depth_spread([_along_the_ray(np.linspace(0.5, 4.5, 101), w)])[0] < 0.1


def test_the_depth_note_is_given_exactly_when_the_depths_are_broad():
    from sceneopt.job.estimate import depth_spread
    from sceneopt.runner import depth_note

    broad = _along_the_ray(np.linspace(0.5, 4.5, 101))  # 90 % within about 3.6 m, the mode at 0.7 m
    note = depth_note([broad, broad], 3)
    assert note is not None and note.startswith("no depth for 2 of 3 detections")
    assert f"{depth_spread([broad])[0]:.2f} m" in note and "0.70 m" in note
    assert depth_note([_along_the_ray(np.linspace(0.69, 0.71, 101))], 1) is None
    assert depth_note([], 4) is None


def test_a_run_without_depth_says_how_broad_its_depths_are(scene_dir, ckpt, tmp_path):
    # Photos without depth gave garbage in silence: the run says when its depths are that broad.
    from sceneopt.job.estimate import depth_spread
    from sceneopt.runner import DEPTH_SPREAD_WARNING, RunOptions, run

    opts = RunOptions(num_samples=32, use_depth=False, rrd=False)
    result = run(scene_dir, estimator=ckpt, gt_boxes=True, options=opts)
    width, depth = depth_spread(result.distributions)
    said = [n for n in result.notes if n.startswith("no depth for")]
    assert bool(said) == (width > DEPTH_SPREAD_WARNING * depth)
    if said:
        assert f"{width:.2f} m" in said[0] and f"{depth:.2f} m" in said[0]
    with_depth = run(scene_dir, estimator=ckpt, gt_boxes=True, options=RunOptions(num_samples=32, rrd=False))
    assert not [n for n in with_depth.notes if n.startswith("no depth for")]  # every image has depth
