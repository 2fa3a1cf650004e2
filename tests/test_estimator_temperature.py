"""The temperatures, the depth σ scale and the coordinate scale a checkpoint carries: checked once, read by
the estimator for RGB-only and for RGB-D inference, overridden by ``EstimatorOptions``, kept by an
export."""

from __future__ import annotations

import numpy as np
import pytest

from eprogdr.bop.dataset import BopDataset, load_depth, load_rgb
from eprogdr.checkpoints.contents import read_estimator_checkpoint
from eprogdr.checkpoints.io import export_checkpoint, load_checkpoint, save_checkpoint
from eprogdr.errors import InputError
from eprogdr.estimator import DEMO, Estimator, EstimatorOptions, resolve_checkpoint
from eprogdr.estimator.dataset_predict import ground_truth_detections
from eprogdr.estimator.temperature import Calibration


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    ck = load_checkpoint(resolve_checkpoint(DEMO))
    ck["calibration"] = {"temperature_rgb": 0.5, "temperature_rgbd": 2.0, "depth_sigma_scale": 0.5}
    path = tmp_path_factory.mktemp("calibrated") / "demo_calibrated.pt"
    save_checkpoint(path, ck)
    return path


def test_a_calibration_is_two_checked_temperatures_and_a_depth_sigma_scale():
    c = Calibration(0.4, 0.3, 0.5)
    assert (c.temperature(False), c.temperature(True), c.depth_sigma_scale) == (0.4, 0.3, 0.5)
    assert Calibration() == Calibration(1.0, 1.0, 1.0)
    for field in ("temperature_rgb", "temperature_rgbd", "depth_sigma_scale"):
        for bad in (0.0, -1.0, float("nan"), float("inf"), True, "0.5", 1e4):
            with pytest.raises(InputError, match=field):
                Calibration(**{field: bad})
    for bad in (0.0, 1e-3, 1e3):
        with pytest.raises(InputError, match="depth_sigma_scale"):
            EstimatorOptions(depth_sigma_scale=bad)
    assert Calibration(coordinate_scale=1.03).coordinate_scale == 1.03
    for bad in (0.0, 0.49, 2.01, float("nan"), True, "1"):
        with pytest.raises(InputError, match="coordinate_scale"):
            Calibration(coordinate_scale=bad)
        with pytest.raises(InputError, match="coordinate_scale"):
            EstimatorOptions(coordinate_scale=bad)


def test_the_estimator_takes_the_checkpoints_temperature_per_input(calibrated):
    est = Estimator.from_checkpoint(calibrated, device="cpu")
    assert est.calibration == Calibration(0.5, 2.0, 0.5)
    assert (est.temperature(False), est.temperature(True), est.depth_sigma_scale()) == (0.5, 2.0, 0.5)
    opts = EstimatorOptions(temperature=1.0, depth_sigma_scale=2.0)
    fixed = Estimator.from_checkpoint(calibrated, device="cpu", options=opts)
    assert (fixed.temperature(False), fixed.temperature(True), fixed.depth_sigma_scale()) == (1.0, 1.0, 2.0)
    demo = Estimator.from_checkpoint(DEMO, device="cpu")
    assert demo.temperature(False) == demo.calibration.temperature_rgb


def test_the_checkpoints_temperature_is_the_distribution_it_samples(calibrated, tiny_multiview_dataset):
    # RGB only, the checkpoint's 0.5 gives the covariance of EstimatorOptions(temperature=0.5), half that
    # of temperature 1, and the same mode.
    ds = BopDataset(tiny_multiview_dataset)
    rec = ds.image("test", 0, 0)
    img, dets = load_rgb(rec), ground_truth_detections(rec)
    opts = EstimatorOptions(num_samples=32)
    own = Estimator.from_checkpoint(calibrated, device="cpu", options=opts).predict(img, rec.camera.K, dets)
    ones = Estimator.from_checkpoint(
        calibrated, device="cpu", options=EstimatorOptions(num_samples=32, temperature=1.0)
    ).predict(img, rec.camera.K, dets)
    half = Estimator.from_checkpoint(
        calibrated, device="cpu", options=EstimatorOptions(num_samples=32, temperature=0.5)
    ).predict(img, rec.camera.K, dets)
    pairs = [(a, b, c) for a, b, c in zip(own, ones, half, strict=True) if a is not None and b is not None]
    assert pairs
    for a, b, c in pairs:
        np.testing.assert_allclose(a.mode, b.mode, atol=1e-5)
        np.testing.assert_allclose(a.covariance, 0.5 * b.covariance, rtol=1e-3)
        np.testing.assert_allclose(a.log_weights, c.log_weights)


def test_the_coordinate_scale_moves_the_pose_along_its_ray_by_that_factor(tiny_multiview_dataset):
    # The demo objects' boxes are centred on their origins: coordinates scaled by s about the centre are
    # the same image under the translation scaled by s, so the mode keeps its rotation and its distance
    # grows by s exactly (up to the solver's tolerance); RGB-only and RGB-D alike take the scaled points.
    ds = BopDataset(tiny_multiview_dataset)
    rec = ds.image("test", 0, 0)
    img, dets = load_rgb(rec), ground_truth_detections(rec)
    modes = {}
    for s in (1.0, 1.1):
        est = Estimator.from_checkpoint(
            DEMO, device="cpu", options=EstimatorOptions(num_samples=32, coordinate_scale=s)
        )
        assert est.coordinate_scale() == s
        modes[s] = [d.mode if d is not None else None for d in est.predict(img, rec.camera.K, dets)]
        out, _, _ = est.forward(img, rec.camera.K, dets)
        modes[s, "x3d"] = out.x3d.numpy()
    np.testing.assert_allclose(modes[1.1, "x3d"], 1.1 * modes[1.0, "x3d"], rtol=1e-5, atol=1e-7)
    pairs = [(a, b) for a, b in zip(modes[1.0], modes[1.1], strict=True) if a is not None and b is not None]
    assert pairs
    for a, b in pairs:
        np.testing.assert_allclose(b[:3, :3], a[:3, :3], atol=2e-3)
        np.testing.assert_allclose(b[:3, 3], 1.1 * a[:3, 3], rtol=2e-3)


def test_an_export_keeps_the_calibration(calibrated, tmp_path):
    out = tmp_path / "exported.pt"
    export_checkpoint(calibrated, out)
    assert read_estimator_checkpoint(out).calibration == Calibration(0.5, 2.0, 0.5)


def test_a_checkpoint_calibrated_before_the_depth_scale_keeps_the_refinements_sigma(tmp_path):
    ck = load_checkpoint(resolve_checkpoint(DEMO))
    ck["calibration"] = {"temperature_rgb": 0.35, "temperature_rgbd": 0.5}
    path = tmp_path / "two_temperatures.pt"
    save_checkpoint(path, ck)
    assert read_estimator_checkpoint(path).calibration == Calibration(0.35, 0.5, 1.0)


def test_the_depth_sigma_scale_multiplies_the_measured_sigma(calibrated, tiny_multiview_dataset):
    # RGB-D on a rendered image: the depth prior of the checkpoint's scale 0.5 is the depth prior of scale
    # 1 with half its σ (the same measured depth), and it narrows the samples' spread along the ray
    ds = BopDataset(tiny_multiview_dataset)
    rec = ds.image("test", 0, 0)
    img, depth, dets = load_rgb(rec), load_depth(rec), ground_truth_detections(rec)
    priors, spreads = {}, {}
    for scale in (0.5, 1.0):
        opts = EstimatorOptions(num_samples=64, temperature=1.0, depth_sigma_scale=scale)
        est = Estimator.from_checkpoint(calibrated, device="cpu", options=opts, models=ds.models())
        measure = est._depth_prior

        def record(*args, measure=measure, scale=scale):
            priors[scale] = measure(*args)
            return priors[scale]

        est._depth_prior = record
        dists = est.predict(img, rec.camera.K, dets, depth)
        spreads[scale] = [
            float(np.sqrt(np.sum(np.exp(d.log_weights) * (d.samples[:, 2, 3] - d.mode[2, 3]) ** 2)))
            for d in dists
            if d is not None
        ]
    half, one = priors[0.5], priors[1.0]
    measured = np.isfinite(one.sigma.numpy())
    assert measured.any()
    np.testing.assert_array_equal(half.z.numpy(), one.z.numpy())
    np.testing.assert_allclose(half.sigma.numpy()[measured], 0.5 * one.sigma.numpy()[measured])
    assert np.median(spreads[0.5]) < 0.8 * np.median(spreads[1.0])


@pytest.mark.parametrize(
    ("value", "field"),
    [
        ({"temperature_rgb": 0.0}, "calibration.temperature_rgb"),
        ({"temperature_rgbd": "hot"}, "calibration.temperature_rgbd"),
        ({"depth_sigma_scale": 0.0}, "calibration.depth_sigma_scale"),
        ({"coordinate_scale": 3.0}, "calibration.coordinate_scale"),
        ({"temperature": 0.5}, "calibration"),  # an unknown key: the message names it and the right ones
        ([0.5, 0.5], "calibration"),
    ],
)
def test_a_crafted_calibration_is_one_line_naming_the_file_and_field(value, field, tmp_path):
    ck = load_checkpoint(resolve_checkpoint(DEMO))
    ck["calibration"] = value
    path = tmp_path / "crafted.pt"
    save_checkpoint(path, ck)
    with pytest.raises(InputError) as err:
        Estimator.from_checkpoint(path, device="cpu")
    assert err.value.field == field and str(path) in str(err.value)
    if isinstance(value, dict) and "temperature" in value:
        assert "temperature_rgb" in str(err.value)
