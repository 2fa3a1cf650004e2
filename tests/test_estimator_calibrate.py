"""``eprogdr calibrate``: the coordinate scale is fitted from the RGB-only modes' distances, the temperature
grid (RGB-D: temperatures × depth σ scales) is scored by running the estimator, the least log-loss wins,
and the copy it writes carries the calibration (the source checkpoint untouched)."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from eprogdr.bop.dataset import BopDataset
from eprogdr.checkpoints import DEMO, DETECTOR, shipped_path
from eprogdr.checkpoints.contents import read_estimator_checkpoint
from eprogdr.checkpoints.io import load_checkpoint, save_checkpoint
from eprogdr.cli import app
from eprogdr.errors import InputError
from eprogdr.estimator import Estimator, EstimatorOptions
from eprogdr.estimator.calibrate import (
    ELLIPSOID_CEILING,
    ELLIPSOID_FLOOR,
    TemperatureFit,
    TemperatureScore,
    check_depth_sigma_scales,
    check_temperatures,
    checkpoint_validation_scenes,
    fit_coordinate_scale,
    score_temperatures,
    write_calibrated,
)
from eprogdr.estimator.temperature import Calibration

runner = CliRunner()


@pytest.fixture(scope="module")
def dataset(tiny_multiview_dataset):
    return BopDataset(tiny_multiview_dataset)


def test_sharper_distributions_put_more_weight_on_their_mode(dataset):
    # the demo network on the tiny scenes: at T = 0.2 the samples crowd the mode, at T = 3 they leave it;
    # which detections are right does not depend on the temperature without depth
    est = Estimator.from_checkpoint(DEMO, device="cpu", options=EstimatorOptions(num_samples=64))
    fit = score_temperatures(est, dataset, "test", [0], (3.0, 0.2, 1.0))
    assert [s.temperature for s in fit.scores] == [0.2, 1.0, 3.0]
    conf = [s.mean_confidence for s in fit.scores]
    assert conf[0] > conf[1] > conf[2]
    assert len({s.accuracy for s in fit.scores}) == 1 and len({s.n for s in fit.scores}) == 1
    assert fit.scores[0].n >= 4
    assert est.options.temperature is None  # the estimator given is not changed
    # the error model broadens with the temperature
    inside = [s.ellipsoid_90 for s in fit.scores]
    assert inside[0] <= inside[1] <= inside[2]
    # the same over the MSSD-right modes, a subset of the ADD(-S)-right ones here
    inside_mssd = [s.ellipsoid_90_mssd for s in fit.scores]
    assert inside_mssd[0] <= inside_mssd[1] <= inside_mssd[2]
    honest = [s for s in fit.scores if s.honest]
    if honest:
        assert fit.best == min(honest, key=lambda s: s.log_loss)
    else:  # every ellipsoid outside the range: the nearest one
        assert fit.best.outside == min(s.outside for s in fit.scores) > 0
    assert {s.depth_sigma_scale for s in fit.scores} == {1.0}  # RGB only: no depth term to scale


def test_with_depth_every_temperature_meets_every_depth_sigma_scale(dataset):
    # a narrower depth measurement puts more of the samples' weight near the mode at each temperature
    est = Estimator.from_checkpoint(
        DEMO, device="cpu", models=dataset.models(), options=EstimatorOptions(num_samples=64)
    )
    fit = score_temperatures(
        est, dataset, "test", [0], (0.5, 1.0), with_depth=True, depth_sigma_scales=(1.0, 0.3)
    )
    assert [(s.temperature, s.depth_sigma_scale) for s in fit.scores] == [
        (0.5, 0.3),
        (0.5, 1.0),
        (1.0, 0.3),
        (1.0, 1.0),
    ]
    conf = {(s.temperature, s.depth_sigma_scale): s.mean_confidence for s in fit.scores}
    assert conf[0.5, 0.3] > conf[0.5, 1.0] and conf[1.0, 0.3] > conf[1.0, 1.0]
    assert est.options.depth_sigma_scale is None


def _median_distance_ratio(estimator, dataset):
    from eprogdr.bop.dataset import load_rgb
    from eprogdr.estimator.dataset_predict import ground_truth_detections, ground_truth_instances

    ratios = []
    for rec in dataset.scene("test", 0).images.values():
        dets = ground_truth_detections(rec, estimator.obj_ids)
        for d, g in zip(
            estimator.predict(load_rgb(rec), rec.camera.K, dets),
            ground_truth_instances(rec, estimator.obj_ids),
            strict=True,
        ):
            if d is not None:
                ratios.append(np.linalg.norm(d.mode[:3, 3]) / np.linalg.norm(g.T_cam_obj[:3, 3]))
    return float(np.median(ratios)), len(ratios)


def test_the_coordinate_scale_puts_the_median_mode_at_the_truths_distance(dataset):
    # fitted with the coordinates as predicted, whatever the estimator's own scale; predicting again at
    # the fitted scale puts the median RGB-only mode at the truth's distance (the demo objects' boxes are
    # centred on their origins, so the translations scale exactly: one pass fits it)
    opts = EstimatorOptions(num_samples=16, coordinate_scale=1.5)
    est = Estimator.from_checkpoint(DEMO, device="cpu", options=opts)
    fit = fit_coordinate_scale(est, dataset, "test", [0])
    assert est.options.coordinate_scale == 1.5  # the fit ran on a copy
    est.options = EstimatorOptions(num_samples=16, coordinate_scale=1.0)
    before, n = _median_distance_ratio(est, dataset)
    assert fit.n == n and fit.median_ratio == pytest.approx(before, rel=1e-6)
    assert fit.scale == pytest.approx(1.0 / before) and fit.in_range
    est.options = EstimatorOptions(num_samples=16, coordinate_scale=fit.scale)
    after, _ = _median_distance_ratio(est, dataset)
    assert after == pytest.approx(1.0, abs=2e-3)
    with pytest.raises(InputError, match="expected scenes"):
        fit_coordinate_scale(est, dataset, "test", [9])


def _fit(losses, inside=(0.8, 0.85, 0.9), scales=(1.0, 1.0, 1.0), inside_add_s=(0.1, 0.1, 0.1)):
    # inside: the 90 % ellipsoid's share over the MSSD-right modes (the floor's); inside_add_s: over the
    # ADD(-S)-right ones, printed only, far below the floor here so that a fit that read it would differ
    temperatures = (0.2, 0.5, 1.0)
    scores = zip(temperatures, losses, inside, scales, inside_add_s, strict=True)
    return TemperatureFit(
        False, tuple(TemperatureScore(t, 10, v, 0.1, 0.5, 0.5, a, s, e) for t, v, e, s, a in scores)
    )


def test_the_best_temperature_is_the_least_log_loss_and_an_end_is_flagged():
    assert _fit((0.9, 0.4, 0.6)).best.temperature == 0.5 and not _fit((0.9, 0.4, 0.6)).at_edge
    assert _fit((0.3, 0.4, 0.6)).best.temperature == 0.2 and _fit((0.3, 0.4, 0.6)).at_edge
    # a depth sigma scale at its grid's end is flagged too, an inner one is not
    assert _fit((0.9, 0.4, 0.6), scales=(0.5, 0.3, 1.0)).at_edge
    assert not _fit((0.9, 0.4, 0.6), scales=(0.3, 0.5, 1.0)).at_edge


def test_the_fit_keeps_the_covariance_an_honest_error_model():
    # the sharpest temperature scores the least log-loss but its 90 % ellipsoid holds 0.6 of the
    # MSSD-right modes' truths: below ELLIPSOID_FLOOR, it is passed over
    assert (ELLIPSOID_FLOOR, ELLIPSOID_CEILING) == (0.75, 0.98)
    assert _fit((0.3, 0.4, 0.6), inside=(0.6, 0.8, 0.9)).best.temperature == 0.5
    # too broad is not honest either: an ellipsoid that holds every right mode's truth is passed over
    assert _fit((0.6, 0.3, 0.4), inside=(0.9, 1.0, 1.0)).best.temperature == 0.2
    assert _fit((0.6, 0.3, 0.4), inside=(0.9, 0.98, 1.0)).best.temperature == 0.5  # the bound is inside
    # none honest: the one nearest the range, from below or from above
    assert _fit((0.3, 0.4, 0.6), inside=(0.4, 0.5, 0.7)).best.temperature == 1.0
    assert _fit((0.3, 0.4, 0.6), inside=(0.74, 1.0, 1.0)).best.temperature == 0.2
    assert _fit((0.3, 0.4, 0.6), inside=(0.5, 0.99, 1.0)).best.temperature == 0.5
    # no right mode at all (NaN): nothing to hold, the log-loss decides
    nan = float("nan")
    assert _fit((0.3, 0.4, 0.6), inside=(nan, nan, nan)).best.temperature == 0.2


def test_a_bad_grid_or_scene_names_its_argument(dataset):
    assert check_temperatures([1.0, 0.3]) == (0.3, 1.0)
    for bad, match in (([], "at least one"), ([0.5, 0.5], "distinct"), ([0.0], "temperatures")):
        with pytest.raises(InputError, match=match):
            check_temperatures(bad)
    assert check_depth_sigma_scales([1.0, 0.5]) == (0.5, 1.0)
    for bad, match in (([], "at least one"), ([0.5, 0.5], "distinct"), ([200.0], "depth_sigma_scales")):
        with pytest.raises(InputError, match=match):
            check_depth_sigma_scales(bad)
    est = Estimator.from_checkpoint(DEMO, device="cpu")
    with pytest.raises(InputError, match=r"expected scenes of split 'test' \(\[0, 1\]\), got \[7\]"):
        score_temperatures(est, dataset, "test", [7])


def test_the_copy_carries_the_calibration_and_the_source_is_kept(tmp_path):
    src = shipped_path("estimator", DEMO)
    before = src.read_bytes()
    out = tmp_path / "calibrated.pt"
    write_calibrated(src, out, Calibration(0.35, 0.2, 0.5))
    assert src.read_bytes() == before
    assert read_estimator_checkpoint(out).calibration == Calibration(0.35, 0.2, 0.5)
    a, b = load_checkpoint(src), load_checkpoint(out)
    assert set(b) - set(a) <= {"calibration"}
    assert all(np.array_equal(a["model"][k].numpy(), b["model"][k].numpy()) for k in a["model"])
    with pytest.raises(InputError, match="is a detector checkpoint"):
        write_calibrated(shipped_path(DETECTOR, DEMO), tmp_path / "x.pt", Calibration())


def test_the_command_fits_writes_and_refuses_to_overwrite(tiny_multiview_dataset, tiny_checkpoints, tmp_path):
    out = tmp_path / "calibrated.pt"
    args = [
        "calibrate",
        "--estimator",
        str(tiny_checkpoints["phase2"]),
        "--dataset",
        str(tiny_multiview_dataset),
    ]
    args += [
        "--split",
        "test",
        "--scenes",
        "0",
        "--temperatures",
        "0.5,2",
        "--depth-sigma-scales",
        "0.5,1",
        "--samples",
        "16",
        "--out",
        str(out),
    ]
    r = runner.invoke(app, args, terminal_width=200)
    assert r.exit_code == 0, r.output
    assert "RGB: temperature fit on scenes [0]" in r.output and "RGB-D: temperature fit" in r.output
    assert "MSSD-right" in r.output
    cal = read_estimator_checkpoint(out).calibration
    assert cal.temperature_rgb in (0.5, 2.0) and cal.temperature_rgbd in (0.5, 2.0)
    assert cal.depth_sigma_scale in (0.5, 1.0)
    line = f"temperature RGB {cal.temperature_rgb:g}, RGB-D {cal.temperature_rgbd:g}, depth sigma x "
    assert f"{line}{cal.depth_sigma_scale:g}, coordinate scale 1.0000" in r.output
    # a few training steps leave the coordinates beyond any scale's reach: said, and the checkpoint's kept
    assert cal.coordinate_scale == 1.0
    assert "outside [0.5, 2], so not applied" in r.output and "the checkpoint's 1 is kept" in r.output
    # a two-value grid's best is always one of its ends
    assert "the best temperature or depth sigma scale is at the grid's end" in r.output
    r = runner.invoke(app, args)
    assert r.exit_code == 2 and "--overwrite" in r.output
    # RGB only: the RGB-D temperature stays the checkpoint's
    out2 = tmp_path / "rgb.pt"
    r = runner.invoke(app, [*args[:-1], str(out2), "--no-depth"])
    assert r.exit_code == 0, r.output
    assert "RGB-D: temperature fit" not in r.output
    assert read_estimator_checkpoint(out2).calibration.temperature_rgbd == 1.0
    assert read_estimator_checkpoint(out2).calibration.depth_sigma_scale == 1.0
    out4 = tmp_path / "unscaled.pt"
    r = runner.invoke(app, [*args[:-1], str(out4), "--no-depth", "--no-coordinate-scale"])
    assert r.exit_code == 0, r.output
    assert "the median RGB-only mode" not in r.output
    # the demo network's coordinates are within reach: the fitted scale is written and printed (on a
    # dataset with all six of its objects' models)
    from eprogdr.synth import SynthConfig, generate_dataset

    six = SynthConfig(split="test", n_scenes=1, views=2, width=160, height=120, seed=1)
    six = generate_dataset(tmp_path / "six", six, show_progress=False)
    out3 = tmp_path / "scaled.pt"
    demo = ["calibrate", "--estimator", "demo", "--dataset", str(six), "--split", "test", "--scenes", "0"]
    demo += ["--temperatures", "0.5,1", "--samples", "16", "--no-depth", "--out", str(out3)]
    r = runner.invoke(app, demo, terminal_width=200)
    assert r.exit_code == 0, r.output
    scale = read_estimator_checkpoint(out3).calibration.coordinate_scale
    assert scale != 1.0 and f"coordinate scale {scale:.4f}: the median RGB-only mode lay at" in r.output


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (("--scenes", "0,x"), "--scenes"),
        (("--scenes", "9"), "--scenes"),
        (("--temperatures", "0.5,hot"), "--temperatures"),
        (("--temperatures", "0.5,0"), "--temperatures"),
        (("--depth-sigma-scales", "0.5,x"), "--depth-sigma-scales"),
        (("--depth-sigma-scales", "0"), "--depth-sigma-scales"),
    ],
)
def test_bad_arguments_are_one_line_naming_them(change, field, tiny_multiview_dataset, tmp_path):
    opts = {
        "--estimator": "demo",
        "--dataset": str(tiny_multiview_dataset),
        "--split": "test",
        "--scenes": "0",
    }
    opts.update({"--temperatures": "0.5,1", "--out": str(tmp_path / "c.pt")})
    opts[change[0]] = change[1]
    r = runner.invoke(app, ["calibrate", *[x for kv in opts.items() for x in kv]])
    assert r.exit_code == 2
    assert f"{field}" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "c.pt").exists()


def test_by_default_the_scenes_are_those_its_training_validated_on(
    tiny_train_dataset, tiny_checkpoints, tmp_path
):
    ds = BopDataset(tiny_train_dataset)
    ck = load_checkpoint(tiny_checkpoints["phase2"])
    n = ck["config"]["val_scenes"]
    split, scenes = checkpoint_validation_scenes(tiny_checkpoints["phase2"], ds)
    assert (split, scenes) == (ck["config"]["split"], ds.scene_ids(split)[-n:])
    del ck["config"]["val_scenes"]
    crafted = tmp_path / "no_val.pt"
    save_checkpoint(crafted, ck)
    with pytest.raises(InputError, match="names no validation scenes") as err:
        checkpoint_validation_scenes(crafted, ds)
    assert err.value.field == "--scenes" and str(crafted) in str(err.value)
