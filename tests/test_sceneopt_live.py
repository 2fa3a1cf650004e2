"""Live fusion (``sceneopt.live``): the live scene after the last view agrees with the batch solve, the
recording has one step per view, ``sceneopt live`` replays and follows a folder, bad input is a note
or one line."""

from __future__ import annotations

import json
import shutil
import threading
import time

import numpy as np
import pytest
import typer
from rerun.chunk import RrdReader
from typer.testing import CliRunner

from eprogdr.bop.images import read_depth, read_rgb
from eprogdr.errors import InputError
from eprogdr.estimator import Estimator, EstimatorOptions
from eprogdr.estimator.dataset_predict import ground_truth_detections
from eprogdr.geometry import invert_pose, so3_log
from sceneopt.cli_live import live_command
from sceneopt.inputs.images import load_image_set
from sceneopt.job.inputs import resolve_models
from sceneopt.live import VIEW_TIMELINE, LiveRecording, LiveScene
from sceneopt.live.scene import LiveOptions

runner = CliRunner()
app = typer.Typer()
app.command("live")(live_command)
app.command("unused")(lambda: None)  # two commands: typer keeps "live" as a subcommand name


class _Cached:
    """The estimator's distributions computed once per image, so the batch and the live solve see
    the same ones (the comparison is of the fusion, not of the sampling)."""

    def __init__(self, est):
        self.est, self.cache = est, {}
        self.obj_ids = est.obj_ids

    def predict(self, image, K, boxes, depth=None, *, image_path=None):
        key = (str(image_path), tuple((b.obj_id, b.bbox) for b in boxes))
        if key not in self.cache:
            self.cache[key] = self.est.predict(image, K, boxes, depth, image_path=image_path)
        return self.cache[key]


@pytest.fixture(scope="module")
def scene_dir(tiny_multiview_dataset):
    return tiny_multiview_dataset / "test" / "000000"


@pytest.fixture(scope="module")
def full_size_scene_dir(tmp_path_factory):
    """One scene of the tiny dataset's objects seen by 3 cameras at 640x480, the size the shipped
    estimator was trained at (at 160x120 its poses are too rough for an unambiguous association)."""
    from eprogdr.synth import generate_dataset
    from tests.synth_fixtures import tiny_multiview_config

    config = tiny_multiview_config().replace(n_scenes=1, width=640, height=480)
    root = generate_dataset(tmp_path_factory.mktemp("live_full") / "data", config, show_progress=False)
    return root / "test" / "000000"


@pytest.fixture(scope="module")
def setup(full_size_scene_dir):
    # The shipped demo estimator: the tiny dataset's objects are demo objects, and the tiny trained
    # checkpoints give poses too rough (σ ~ 0.1 m) for any association to be unambiguous, so the
    # batch and the live front-ends would differ by tie-breaks, not by their fusion.
    # Its distributions untempered (T = 1, broader than its calibrated RGB-D temperature): with the
    # calibrated ones one box's first view lies just beyond the batch front-end's attach threshold
    # while the live one joins it, a tie-break of the two associations, not of the fusion.
    images = load_image_set(full_size_scene_dir)
    models, _ = resolve_models(None, images, [])
    opts = EstimatorOptions(num_samples=32, temperature=1.0)
    est = Estimator.from_checkpoint("demo", options=opts, models=models)
    return images, models, _Cached(est)


def _views(images, obj_ids):
    for im in images.im_ids:
        r = images.records[im]
        depth = read_depth(r.depth_path, r.camera.depth_scale) if r.depth_path is not None else None
        yield im, r, read_rgb(r.rgb_path), depth, ground_truth_detections(r, tuple(obj_ids))


def _live(images, models, est, cameras, tmp_path=None):
    rec = None if tmp_path is None else LiveRecording(tmp_path / "live.rrd", models=models)
    live = LiveScene(models, est, cameras=cameras, on_view=None if rec is None else rec.on_view)
    for im, r, rgb, depth, boxes in _views(images, est.obj_ids):
        live.add_view(
            rgb, r.camera.K, r.camera.T_world_cam, depth, view_id=im, detections=boxes, image_path=r.rgb_path
        )
    return live, rec


def _batch(images, models, est, cameras):
    from eprogdr.distribution import DetectionDistribution
    from sceneopt.job.fuse import optimize

    dists = []
    for im, r, rgb, depth, boxes in _views(images, est.obj_ids):
        for _b, d in zip(
            boxes, est.predict(rgb, r.camera.K, boxes, depth, image_path=r.rgb_path), strict=True
        ):
            if d is not None:
                dists.append(DetectionDistribution(images.scene_id, im, d))
    return optimize(images.as_dataset(models), dists, split=images.split, cameras=cameras)[0].estimate


def _match(live_objs, batch_objs):
    """Pairs (live, batch) of the same label, nearest first, one-to-one."""
    pairs = sorted(
        (float(np.linalg.norm(a.T_world_obj[:3, 3] - b.T_world_obj[:3, 3])), i, j)
        for i, a in enumerate(live_objs)
        for j, b in enumerate(batch_objs)
        if a.obj_id == b.obj_id
    )
    used_a, used_b, out = set(), set(), []
    for _, i, j in pairs:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            out.append((live_objs[i], batch_objs[j]))
    return out


def test_live_after_the_last_view_agrees_with_the_batch_solve_known_cameras(setup, tmp_path):
    images, models, est = setup
    live, rec = _live(images, models, est, "known", tmp_path)
    batch = _batch(images, models, est, "known")
    final = live.estimate
    assert sorted(o.obj_id for o in final.objects) == sorted(o.obj_id for o in batch.objects)
    pairs = _match(final.objects, batch.objects)
    assert len(pairs) == len(batch.objects)
    for a, b in pairs:
        # Translation within 3σ of the batch covariance (body-frame v block, rotated to the world),
        # plus 1 mm for the two solvers' stopping rules.
        R = b.T_world_obj[:3, :3]
        sigma = np.sqrt(np.clip(np.diag(R @ b.covariance[3:, 3:] @ R.T), 0, None))
        err = np.abs(a.T_world_obj[:3, 3] - b.T_world_obj[:3, 3])
        assert np.all(err <= 3 * sigma + 1e-3), (a.obj_id, err, sigma)
        # Rotation within 3σ of the batch covariance's ω block (body frame), up to the object's
        # symmetries (the two solvers may settle on different members), plus 1 mrad.
        syms = live.symmetries[a.obj_id]
        omegas = [so3_log(b.T_world_obj[:3, :3].T @ a.T_world_obj[:3, :3] @ S[:3, :3]) for S in syms]
        omega = np.abs(min(omegas, key=np.linalg.norm))
        sigma_rot = np.sqrt(np.clip(np.diag(b.covariance[:3, :3]), 0, None))
        assert np.all(omega <= 3 * sigma_rot + 1e-3), (a.obj_id, omega, sigma_rot)
    assert [v.view_id for v in live.views] == images.im_ids and len(live.problem.views) == len(images.im_ids)


def test_the_recording_has_one_step_per_view(setup, tmp_path):
    images, models, est = setup
    live, rec = _live(images, models, est, "known", tmp_path)
    store = RrdReader(rec.path).store()
    steps = set()
    for chunk in store.stream().filter(content="/scene_000000/world/objects/**").to_chunks():
        batch = chunk.to_record_batch()
        if VIEW_TIMELINE in batch.schema.names:
            steps |= set(batch.column(VIEW_TIMELINE).to_pylist())
    assert steps == set(range(len(images.im_ids)))
    assert rec.steps == len(images.im_ids)


def test_the_live_scene_says_where_to_look_next(setup):
    from sceneopt.nbv import RankedView

    images, models, est = setup
    live, _ = _live(images, models, est, "known")
    best = live.next_best_views(k=2, n_candidates=12)
    assert len(best) == 2 and all(isinstance(v, RankedView) for v in best)
    assert best[0].gain >= best[1].gain >= 0.0 and all(np.isfinite(v.gain) for v in best)


def test_unknown_cameras_give_the_batch_objects_and_relative_poses(setup):
    """Looser: a camera placed from the fused objects starts where the batch RANSAC would, and both
    solve the same objects; compare relative poses (each has its own gauge)."""
    images, models, est = setup
    # The tiny estimator's poses are rough: placing a camera asks for 2 agreeing detections within the
    # RANSAC gate; the batch needs 3 per view pair. Views that neither can place stay out of both.
    live, _ = _live(images, models, est, "unknown")
    batch = _batch(images, models, est, "unknown")
    placed_batch = [g for g in batch.view_groups if len(g) > 1]
    fused_live = [v.view_id for v in live.views]
    assert fused_live[0] == images.im_ids[0]
    skipped = set(images.im_ids) - set(fused_live)
    for v in skipped:
        assert any(f"view {v}" in n and "cannot be placed" in n for n in live.estimate.notes)
    if not placed_batch:  # the batch links no view pair: the live scene is the first view's objects
        first = [o for o in batch.objects if all(s.view_id == images.im_ids[0] for s in o.support)]
        assert len(live.estimate.objects) >= len(first)
        return
    # Both place the same views with the first one; relative camera poses agree.
    cams_l = {c.view_id: c.T_world_cam for c in live.estimate.cameras}
    cams_b = {c.view_id: c.T_world_cam for c in batch.cameras}
    g = placed_batch[0]
    for v in g[1:]:
        if v in cams_l and g[0] in cams_l:
            rel_l = invert_pose(cams_l[g[0]]) @ cams_l[v]
            rel_b = invert_pose(cams_b[g[0]]) @ cams_b[v]
            assert np.linalg.norm(rel_l[:3, 3] - rel_b[:3, 3]) < 0.05


def _synthetic_unknown_scene():
    """A scene with accurate distributions (simulated around the truth) so that every camera can be
    placed: 3 views of 4 objects."""
    from sceneopt.toy_problem import toy_scene

    return toy_scene(4, 3, 1, cameras="unknown", seed=5)


def test_place_camera_finds_the_relative_pose_from_the_fused_objects():
    from sceneopt.live.scene import _Object, place_camera

    scene = _synthetic_unknown_scene()
    p = scene.problem
    T0 = scene.T_world_cam[0]
    # Objects "fused" from view 0 in its own frame; view 1's camera must come out as T0⁻¹ T1.
    objs = {}
    for k, obj in enumerate(p.objects):
        objs[k] = _Object(obj.obj_id, invert_pose(T0) @ scene.T_world_obj[k], 0.0)
    dets1 = [d for d in p.detections if d.view_id == 1]
    labels = {d.obj_id for d in p.detections}
    syms = {o: np.eye(4)[None] for o in labels}  # the toy objects are asymmetric boxes
    corners = {
        o: np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.04, 0.04) for z in (-0.03, 0.03)])
        for o in labels
    }
    placed = place_camera(dets1, objs, syms, corners, LiveOptions().placement, 2)
    assert placed is not None and len(placed.inliers) >= 2
    expected = invert_pose(T0) @ scene.T_world_cam[1]
    assert np.linalg.norm(placed.T_world_cam[:3, 3] - expected[:3, 3]) < 0.03


def test_bad_input_is_one_error_or_a_note(setup, scene_dir):
    images, models, est = setup
    im, r, rgb, depth, boxes = next(_views(images, est.obj_ids))
    live = LiveScene(models, est, cameras="unknown")
    with pytest.raises(InputError, match="K"):
        live.add_view(rgb, np.eye(3), detections=boxes)  # intrinsics that do not fit the image
    with pytest.raises(InputError, match="T_world_cam"):
        LiveScene(models, est, cameras="known").add_view(rgb, r.camera.K, detections=boxes)
    live.add_view(rgb, r.camera.K, depth=depth, view_id=0, detections=boxes)
    # A view that sees none of the objects: a far-away box of one label the scene has no instance near.
    n_before = len(live.estimate.objects)
    far = [boxes[0]]
    e = live.add_view(rgb[::-1, ::-1].copy(), r.camera.K, view_id=1, detections=far)
    if not live.reports[-1].added:
        assert any("view 1" in n and "cannot be placed" in n for n in e.notes)
        assert len(e.objects) == n_before and [v.view_id for v in live.views] == [0]


def _flat(r):
    return " ".join(r.output.split())


def test_cli_replays_a_scene_folder(scene_dir, tmp_path):
    out = tmp_path / "out"
    r = runner.invoke(
        app,
        [
            "live",
            str(scene_dir),
            "--out",
            str(out),
            "--estimator",
            "demo",
            "--models",
            "demo",
            "--gt-boxes",
            "--replay",
            "--samples",
            "32",
        ],
    )
    assert r.exit_code == 0, r.output
    for im in range(3):
        assert f"view {im} (" in r.output
    assert "objects" in r.output and (out / "scene.rrd").is_file()
    RrdReader(out / "scene.rrd").store()
    _next_view_between_pictures(out, tmp_path)


def _next_view_between_pictures(out, tmp_path):
    """`sceneopt next-view` on the folder `sceneopt live` writes: two ranked rows and the recording."""
    from sceneopt.cli import app as sceneopt_app

    rrd = tmp_path / "next.rrd"
    args = ["next-view", str(out), "--k", "2", "--n-candidates", "8", "--rrd", str(rrd)]
    r = runner.invoke(sceneopt_app, args)
    assert r.exit_code == 0, r.output
    cells = [line.split("│")[1].strip() for line in r.output.splitlines() if line.startswith("│")]
    assert [c for c in cells if c.isdigit()] == ["1", "2"], r.output
    assert rrd.is_file()


def test_cli_connect_to_no_viewer_says_so_and_still_writes_the_recording(scene_dir, tmp_path, monkeypatch):
    import sceneopt.live.recording as recording

    # Whatever listens on this machine, the command is told that no viewer is there.
    monkeypatch.setattr(recording, "viewer_reachable", lambda *a, **k: False)
    out = tmp_path / "out"
    args = ["live", str(scene_dir), "--out", str(out), "--estimator", "demo", "--models", "demo"]
    r = runner.invoke(app, [*args, "--gt-boxes", "--replay", "--samples", "32", "--connect"])
    assert r.exit_code == 0, r.output
    assert "note: no rerun viewer at 127.0.0.1:9876" in " ".join(r.output.split())
    assert (out / "scene.rrd").is_file()
    RrdReader(out / "scene.rrd").store()


def _copy_views_then_entries(src, folder, names, extra=None):
    """Copy src's images into folder as names (each image first, then its cameras.json entry); extra:
    {position: (file name, bytes)} files written, with an entry, before the image at that position."""
    entries = {}
    for k, (im, name) in enumerate(zip(src.im_ids, names, strict=True)):
        if extra and k in extra:
            bad, data = extra[k]
            (folder / bad).write_bytes(data)
            rec0 = src.records[src.im_ids[0]]
            entries[bad] = {"K": rec0.camera.K.tolist(), "T_world_cam": rec0.camera.T_world_cam.tolist()}
        rec = src.records[im]
        shutil.copy(rec.rgb_path, folder / name)
        time.sleep(0.3)  # the image first, its entry after: it must wait for the entry
        entries[name] = {"K": rec.camera.K.tolist(), "T_world_cam": rec.camera.T_world_cam.tolist()}
        tmp = folder / "cameras.json.tmp"
        tmp.write_text(json.dumps({"images": entries}))
        tmp.replace(folder / "cameras.json")
        time.sleep(0.5)


def test_cli_a_corrupt_image_arriving_mid_run_is_reported_and_skipped(scene_dir, tmp_path):
    src = load_image_set(scene_dir)
    folder = tmp_path / "incoming"
    folder.mkdir()
    names = [f"{im:06d}.png" for im in src.im_ids]
    # Between the first and the second view, a file that is no image (a transfer cut short).
    extra = {1: ("000000_cut.png", b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)}
    t = threading.Thread(target=_copy_views_then_entries, args=(src, folder, names, extra))
    t.start()
    out = tmp_path / "out"
    args = ["live", str(folder), "--out", str(out), "--models", "demo", "--estimator", "demo"]
    args += ["--detector", "demo", "--cameras", "known", "--poll", "0.2", "--timeout", "3", "--samples", "32"]
    r = runner.invoke(app, args)
    t.join()
    assert r.exit_code == 0, r.output
    flat = " ".join(r.output.split())
    assert "(000000_cut.png): skipped:" in flat, r.output
    fused = [line for line in r.output.splitlines() if " detections, " in line]
    assert len(fused) == len(names), r.output  # every good view after it still fused
    assert (out / "scene.rrd").is_file()
    # The views were numbered as they came (the cut file took id 1): next-view still finds each one.
    views = json.loads((out / "run_inputs.json").read_text())["views"]
    assert [v["name"] for v in views] == names and [v["view_id"] for v in views] == [0, 2, 3]
    _next_view_between_pictures(out, tmp_path)


def test_cli_follows_a_folder_as_images_arrive(scene_dir, tmp_path):
    src = load_image_set(scene_dir)
    folder = tmp_path / "incoming"
    folder.mkdir()
    names = [f"{im:06d}.png" for im in src.im_ids]
    t = threading.Thread(target=_copy_views_then_entries, args=(src, folder, names))
    t.start()
    out = tmp_path / "out"
    r = runner.invoke(
        app,
        [
            "live",
            str(folder),
            "--out",
            str(out),
            "--models",
            "demo",
            "--estimator",
            "demo",
            "--detector",
            "demo",
            "--cameras",
            "known",
            "--poll",
            "0.2",
            "--timeout",
            "3",
            "--samples",
            "32",
        ],
    )
    t.join()
    assert r.exit_code == 0, r.output
    for im in range(3):
        assert f"view {im} ({im:06d}.png)" in r.output, r.output
    assert (out / "scene.rrd").is_file()


def test_cli_bad_input_is_one_line(scene_dir, tmp_path):
    r = runner.invoke(app, ["live", str(tmp_path / "nope"), "--out", str(tmp_path / "o"), "--gt-boxes"])
    assert r.exit_code == 2 and "image folder not found" in _flat(r)
    r = runner.invoke(app, ["live", str(scene_dir), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "give exactly one of --detector and --gt-boxes" in _flat(r)
    # An earlier run's folder (or anything else in it) is not replaced without --overwrite.
    (tmp_path / "earlier").mkdir()
    (tmp_path / "earlier" / "scene.json").write_text("{}")
    args = ["live", str(scene_dir), "--out", str(tmp_path / "earlier"), "--gt-boxes", "--replay"]
    r = runner.invoke(app, args)
    assert r.exit_code == 2 and "is a folder that is not empty; pass --overwrite" in _flat(r)
    assert (tmp_path / "earlier" / "scene.json").read_text() == "{}"
    r = runner.invoke(app, ["live", str(scene_dir), "--out", str(scene_dir), "--gt-boxes", "--replay"])
    assert r.exit_code == 2 and "is also the input FOLDER" in _flat(r)
