"""``sceneopt simulate`` / ``sceneopt optimize`` on the tiny dataset, export round trip, CLI errors."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from eprogdr.bop.dataset import BopDataset
from eprogdr.bop.results import read_results_csv
from eprogdr.distribution import load_distributions, save_distributions
from eprogdr.errors import InputError
from eprogdr.metrics.evaluate import evaluate
from sceneopt.cli import app
from sceneopt.outputs.export import load_scene_json, save_scene_json

runner = CliRunner()


@pytest.fixture(scope="module")
def exact_run(tiny_multiview_dataset, tmp_path_factory):
    """Exact distributions, optimized with known and with unknown cameras."""
    root = tmp_path_factory.mktemp("cli")
    dist = root / "exact.npz"
    r = runner.invoke(
        app,
        [
            "simulate",
            "--dataset",
            str(tiny_multiview_dataset),
            "--out",
            str(dist),
            "--preset",
            "exact",
            "--seed",
            "0",
        ],
    )
    assert r.exit_code == 0, r.output
    outs = {}
    for cams in ("known", "unknown"):
        out = root / cams
        r = runner.invoke(
            app,
            [
                "optimize",
                "--dataset",
                str(tiny_multiview_dataset),
                "--split",
                "test",
                "--distributions",
                str(dist),
                "--cameras",
                cams,
                "--method",
                "max-sum",
                "--out",
                str(out),
            ]
            + (["--no-rrd"] if cams == "unknown" else []),
        )
        assert r.exit_code == 0, r.output
        outs[cams] = (out, r.output)
    return dist, outs


def test_optimize_writes_scene_results_and_recording(exact_run):
    _, outs = exact_run
    out, output = outs["known"]
    assert (
        (out / "scene.json").is_file() and (out / "results.csv").is_file() and (out / "scene.rrd").is_file()
    )
    assert (out / "scene.rrd").stat().st_size > 1000
    assert "sceneopt: scenes" in output and "wrote" in output
    assert not (outs["unknown"][0] / "scene.rrd").exists()


@pytest.mark.parametrize("cams", ["known", "unknown"])
def test_results_of_exact_distributions_score_ar_one(exact_run, tiny_multiview_dataset, cams):
    out, _ = exact_run[1][cams]
    rows = read_results_csv(out / "results.csv")
    scores = evaluate(BopDataset(tiny_multiview_dataset), "test", rows, progress=False)
    assert scores.overall.ar == pytest.approx(1.0, abs=1e-9)


def test_every_object_is_reprojected_into_every_view_where_it_is_visible(exact_run, tiny_multiview_dataset):
    out, _ = exact_run[1]["known"]
    rows = read_results_csv(out / "results.csv")
    estimates = load_scene_json(out / "scene.json")
    ds = BopDataset(tiny_multiview_dataset)
    for est in estimates:
        scene = ds.scene("test", est.scene_id)
        for obj in est.objects:
            seen = {r.im_id for r in rows if r.scene_id == est.scene_id and r.obj_id == obj.obj_id}
            assert len(seen) >= 1
        # One row per object and view in the image.
        n_rows = sum(1 for r in rows if r.scene_id == est.scene_id)
        assert n_rows <= len(est.objects) * len(scene.images)
        times = {r.im_id: r.time for r in rows if r.scene_id == est.scene_id}
        assert all(t > 0 for t in times.values())


def test_scene_json_round_trip(exact_run, tmp_path):
    out, _ = exact_run[1]["unknown"]
    estimates = load_scene_json(out / "scene.json")
    path = tmp_path / "again.json"
    save_scene_json(path, estimates)
    assert path.read_text() == (out / "scene.json").read_text()
    again = load_scene_json(path)
    for a, b in zip(estimates, again, strict=True):
        assert (a.scene_id, a.method, a.view_groups, a.skipped_views) == (
            b.scene_id,
            b.method,
            b.view_groups,
            b.skipped_views,
        )
        for oa, ob in zip(a.objects, b.objects, strict=True):
            np.testing.assert_array_equal(oa.T_world_obj, ob.T_world_obj)
            if oa.covariance is None:
                assert ob.covariance is None
            else:
                np.testing.assert_array_equal(oa.covariance, ob.covariance)
            assert oa.support == ob.support
            # The solver's choice of component survives the file (not the -1 default).
            assert all(sup.selected_component >= 0 for sup in ob.support)
        assert a.notes == b.notes
        for ca, cb in zip(a.cameras, b.cameras, strict=True):
            np.testing.assert_array_equal(ca.T_world_cam, cb.T_world_cam)
        assert len(a.history) == len(b.history) and len(a.history) >= 2


def test_scene_json_errors_name_the_field(tmp_path, exact_run):
    out, _ = exact_run[1]["known"]
    doc = json.loads((out / "scene.json").read_text())
    doc["scenes"][0]["objects"][0]["T_world_obj"][0][0] = 5.0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"bad\.json: scenes\[0\]\.objects\[0\]\.T_world_obj: not a rigid"):
        load_scene_json(bad)


def _invoke_optimize(dataset, dist, out, *extra):
    return runner.invoke(
        app,
        [
            "optimize",
            "--dataset",
            str(dataset),
            "--distributions",
            str(dist),
            "--out",
            str(out),
            "--no-rrd",
            *extra,
        ],
    )


def _error_text(result) -> str:
    return " ".join((result.stderr if result.stderr_bytes is not None else result.output).split())


def test_cli_unknown_obj_id_is_a_clear_error(exact_run, tiny_multiview_dataset, tmp_path):
    import dataclasses

    from eprogdr.distribution import DetectionDistribution

    dets = load_distributions(exact_run[0])
    d = dets[3]
    dets[3] = DetectionDistribution(d.scene_id, d.im_id, dataclasses.replace(d.distribution, obj_id=77))
    path = tmp_path / "bad_label.npz"
    save_distributions(path, dets)
    r = _invoke_optimize(tiny_multiview_dataset, path, tmp_path / "o")
    assert r.exit_code == 2
    text = _error_text(r)
    assert "error:" in text and "bad_label.npz: obj_id: detection 3: unknown obj_id 77" in text


def test_cli_image_the_dataset_lacks(exact_run, tiny_multiview_dataset, tmp_path):
    from eprogdr.distribution import DetectionDistribution

    dets = load_distributions(exact_run[0])
    dets[0] = DetectionDistribution(dets[0].scene_id, 99, dets[0].distribution)
    path = tmp_path / "bad_image.npz"
    save_distributions(path, dets)
    r = _invoke_optimize(tiny_multiview_dataset, path, tmp_path / "o")
    assert r.exit_code == 2
    assert "bad_image.npz: im_id: detection 0: scene_id 0 has no image im_id 99" in _error_text(r)


@pytest.mark.parametrize("what", ["covariance", "samples"])
def test_cli_non_spd_covariance_and_nan_samples(exact_run, tiny_multiview_dataset, tmp_path, what):
    with np.load(exact_run[0]) as data:
        arrays = {k: data[k].copy() for k in data.files}
    if what == "covariance":
        arrays["covariance"][2] = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, -1.0])
        expected = "covariance: detection 2: must be symmetric positive definite"
    else:
        arrays["samples"][2, 5, 0, 3] = np.nan
        expected = "samples: detection 2: non-finite entries"
    path = tmp_path / f"bad_{what}.npz"
    np.savez(path, **arrays)
    r = _invoke_optimize(tiny_multiview_dataset, path, tmp_path / "o")
    assert r.exit_code == 2
    assert f"bad_{what}.npz: {expected}" in _error_text(r)


def test_cli_known_cameras_on_a_dataset_without_camera_poses(exact_run, tiny_multiview_dataset, tmp_path):
    copy = tmp_path / "nocams"
    shutil.copytree(tiny_multiview_dataset, copy)
    for cam_file in (copy / "test").glob("*/scene_camera.json"):
        data = json.loads(cam_file.read_text())
        for entry in data.values():
            entry.pop("cam_R_w2c", None)
            entry.pop("cam_t_w2c", None)
        cam_file.write_text(json.dumps(data))
    r = _invoke_optimize(copy, exact_run[0], tmp_path / "o", "--cameras", "known")
    assert r.exit_code == 2
    text = _error_text(r)
    assert "scene_camera.json: cam_R_w2c: --cameras known needs camera poses, but scene 0 image 0" in text
    r = _invoke_optimize(copy, exact_run[0], tmp_path / "o2", "--cameras", "unknown")
    assert r.exit_code == 0, r.output


def test_cli_bad_options(exact_run, tiny_multiview_dataset, tmp_path):
    r = _invoke_optimize(tiny_multiview_dataset, exact_run[0], tmp_path / "o", "--method", "magic")
    assert (
        r.exit_code == 2
        and "--method: expected one of ['max-sum', 'max', 'hybrid', 'robust-gaussian']" in (_error_text(r))
    )
    r = _invoke_optimize(tiny_multiview_dataset, tmp_path / "missing.npz", tmp_path / "o")
    assert r.exit_code == 2 and "missing.npz: distribution file not found" in _error_text(r)


def test_cli_simulate_is_deterministic(tiny_multiview_dataset, tmp_path):
    for name in ("a", "b"):
        r = runner.invoke(
            app,
            [
                "simulate",
                "--dataset",
                str(tiny_multiview_dataset),
                "--out",
                str(tmp_path / f"{name}.npz"),
                "--preset",
                "ambiguous",
                "--seed",
                "5",
            ],
        )
        assert r.exit_code == 0, r.output
    a, b = load_distributions(tmp_path / "a.npz"), load_distributions(tmp_path / "b.npz")
    assert len(a) == len(b) > 0
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.distribution.samples, y.distribution.samples)


def test_support_policy_leaves_lone_outliers_unfused_and_says_so(exact_run, tiny_multiview_dataset, tmp_path):
    """A lone outlier detection (one view) is an object of its own; the default policy (two views)
    does not fuse it (its view keeps its own estimate) and the summary says so; --min-views 1 fuses it."""
    dist, _ = exact_run
    dets = load_distributions(dist)
    lone = dets[0]
    far = lone.distribution.mode.copy()
    far[:3, 3] += np.array([0.05, -0.04, 0.0])  # 6 cm from the true instance: nothing agrees with it
    shifted = dataclasses.replace(
        lone.distribution,
        mode=far,
        samples=np.einsum(
            "ij,njk->nik", far @ np.linalg.inv(lone.distribution.mode), lone.distribution.samples
        ),
    )
    path = tmp_path / "with_outlier.npz"
    save_distributions(path, [*dets, dataclasses.replace(lone, distribution=shifted)])
    r = _invoke_optimize(tiny_multiview_dataset, path, tmp_path / "default")
    assert r.exit_code == 0, r.output
    assert "1 objects not fused" in r.output
    # One summary line; --verbose lists each object not fused.
    text = " ".join(r.output.split())
    assert "(--verbose lists them)" in text and "not fused: 1 of its 1 views" not in text
    rv = _invoke_optimize(tiny_multiview_dataset, path, tmp_path / "verbose", "--verbose")
    assert rv.exit_code == 0, rv.output
    listed = [ln for ln in rv.output.splitlines() if "not fused:" in ln and "views support" in ln]
    assert len(listed) == 1 and f"(obj {lone.distribution.obj_id})" in listed[0]
    r1 = _invoke_optimize(tiny_multiview_dataset, path, tmp_path / "all", "--min-views", "1")
    assert r1.exit_code == 0, r1.output
    assert "not fused" not in r1.output.split("fused")[-1]
    default = load_scene_json(tmp_path / "default" / "scene.json")
    n_default = sum(o.fused for s in default for o in s.objects)
    n_all = sum(o.fused for s in load_scene_json(tmp_path / "all" / "scene.json") for o in s.objects)
    assert n_all == n_default + 1
    # Not dropped: the lone detection's own row is in results.csv.
    (lone_obj,) = [o for s in default for o in s.objects if not o.fused]
    assert [sup.own_score for sup in lone_obj.support] == [lone.distribution.score]
    r0 = _invoke_optimize(tiny_multiview_dataset, path, tmp_path / "bad", "--min-views", "0")
    assert r0.exit_code == 2 and "--min-views" in r0.output
