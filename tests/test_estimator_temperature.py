"""The temperatures a checkpoint carries: checked once, read by the estimator for RGB-only and for RGB-D
inference, overridden by ``EstimatorOptions.temperature``, kept by an export."""

from __future__ import annotations

import numpy as np
import pytest

from eprogdr.bop.dataset import BopDataset, load_rgb
from eprogdr.checkpoints.contents import read_estimator_checkpoint
from eprogdr.checkpoints.io import export_checkpoint, load_checkpoint, save_checkpoint
from eprogdr.errors import InputError
from eprogdr.estimator import DEMO, Estimator, EstimatorOptions, resolve_checkpoint
from eprogdr.estimator.dataset_predict import ground_truth_detections
from eprogdr.estimator.temperature import Calibration


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    ck = load_checkpoint(resolve_checkpoint(DEMO))
    ck["calibration"] = {"temperature_rgb": 0.5, "temperature_rgbd": 2.0}
    path = tmp_path_factory.mktemp("calibrated") / "demo_calibrated.pt"
    save_checkpoint(path, ck)
    return path


def test_a_calibration_is_two_checked_temperatures():
    c = Calibration(0.4, 0.3)
    assert (c.temperature(False), c.temperature(True)) == (0.4, 0.3)
    assert Calibration() == Calibration(1.0, 1.0)
    for field in ("temperature_rgb", "temperature_rgbd"):
        for bad in (0.0, -1.0, float("nan"), float("inf"), True, "0.5", 1e4):
            with pytest.raises(InputError, match=field):
                Calibration(**{field: bad})


def test_the_estimator_takes_the_checkpoints_temperature_per_input(calibrated):
    est = Estimator.from_checkpoint(calibrated, device="cpu")
    assert est.calibration == Calibration(0.5, 2.0)
    assert (est.temperature(False), est.temperature(True)) == (0.5, 2.0)
    fixed = Estimator.from_checkpoint(calibrated, device="cpu", options=EstimatorOptions(temperature=1.0))
    assert (fixed.temperature(False), fixed.temperature(True)) == (1.0, 1.0)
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


def test_an_export_keeps_the_calibration(calibrated, tmp_path):
    out = tmp_path / "exported.pt"
    export_checkpoint(calibrated, out)
    assert read_estimator_checkpoint(out).calibration == Calibration(0.5, 2.0)


@pytest.mark.parametrize(
    ("value", "field"),
    [
        ({"temperature_rgb": 0.0}, "calibration.temperature_rgb"),
        ({"temperature_rgbd": "hot"}, "calibration.temperature_rgbd"),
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
