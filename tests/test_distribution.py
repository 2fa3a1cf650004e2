"""The pose distribution contract: validation on construction, npz round trip, errors on load."""

from __future__ import annotations

import numpy as np
import pytest

from eprogdr.distribution import (
    DetectionDistribution,
    PoseDistribution,
    load_distributions,
    mode_estimates,
    save_distributions,
)
from eprogdr.errors import InputError
from eprogdr.geometry import make_pose, se3_exp


def _dist(k: int = 6, seed: int = 0, dtype=np.float64, **overrides) -> PoseDistribution:
    rng = np.random.default_rng(seed)
    mode = make_pose(np.eye(3), [0.0, 0.0, 0.5])
    samples = (mode @ se3_exp(rng.normal(scale=0.02, size=(k, 6)))).astype(dtype)
    logw = rng.normal(size=k)
    logw -= np.log(np.exp(logw).sum())
    fields = dict(
        obj_id=2,
        score=0.7,
        bbox=[1, 2, 30, 40],
        mode=mode,
        covariance=np.eye(6) * 1e-4,
        samples=samples,
        log_weights=logw,
        log_density=rng.normal(size=k),
        cost_at_mode=3.5,
    )
    fields.update(overrides)
    return PoseDistribution(**fields)


def test_round_trip_with_padding(tmp_path):
    dets = [DetectionDistribution(1, 4, _dist(6, 0)), DetectionDistribution(1, 5, _dist(3, 1))]
    path = tmp_path / "d.npz"
    save_distributions(path, dets)
    back = load_distributions(path)
    assert [(d.scene_id, d.im_id) for d in back] == [(1, 4), (1, 5)]
    for a, b in zip(dets, back, strict=True):
        assert b.distribution.num_samples == a.distribution.num_samples
        for name in ("bbox", "mode", "covariance", "samples", "log_weights", "log_density"):
            np.testing.assert_array_equal(getattr(a.distribution, name), getattr(b.distribution, name))
        assert b.distribution.obj_id == 2 and b.distribution.cost_at_mode == 3.5
    with pytest.raises(ValueError):
        back[0].distribution.samples[0, 0, 0] = 1.0  # read-only


def test_float32_samples_accepted():
    assert _dist(dtype=np.float32).samples.dtype == np.float32


@pytest.mark.parametrize(
    ("overrides", "field", "text"),
    [
        ({"score": 1.5}, "score", "[0, 1]"),
        ({"covariance": -np.eye(6)}, "covariance", "positive definite"),
        ({"mode": np.diag([1.0, 1.0, -1.0, 1.0])}, "mode", "orthonormal"),
        ({"log_weights": np.zeros(6)}, "log_weights", "normalised"),
        ({"log_weights": np.full(6, -np.inf)}, "log_weights", "all weights are zero"),
        ({"log_density": np.zeros(5)}, "log_density", "shape"),
        ({"bbox": [1, 2, 3]}, "bbox", "x, y, w, h"),
    ],
)
def test_invalid_fields_are_named(overrides, field, text):
    with pytest.raises(InputError, match=text) as err:
        _dist(**overrides)
    assert err.value.field == field


def test_nan_samples_rejected():
    d = _dist()
    samples = np.array(d.samples)
    samples[2, 0, 3] = np.nan
    with pytest.raises(InputError, match="samples: non-finite"):
        _dist(samples=samples)


def test_load_names_file_array_and_detection(tmp_path):
    path = tmp_path / "d.npz"
    save_distributions(
        path, [DetectionDistribution(0, 1, _dist()), DetectionDistribution(0, 2, _dist(seed=3))]
    )
    with np.load(path) as data:
        arrays = dict(data)
    arrays["covariance"][1] = -np.eye(6)
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(InputError, match=r"bad\.npz: covariance: detection 1: .*positive definite"):
        load_distributions(bad)
    del arrays["samples"]
    np.savez(bad, **arrays)
    with pytest.raises(InputError, match="missing arrays \\['samples'\\]"):
        load_distributions(bad)
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable .npz"):
        load_distributions(bad)
    with pytest.raises(InputError, match="not found"):
        load_distributions(tmp_path / "missing.npz")


def test_mode_estimates_are_the_modes_with_their_image_times():
    dets = [DetectionDistribution(3, 1, _dist(seed=0)), DetectionDistribution(3, 2, _dist(seed=1))]
    rows = mode_estimates(dets, {1: 0.25})
    assert [(r.scene_id, r.im_id, r.obj_id, r.time) for r in rows] == [
        (3, 1, dets[0].distribution.obj_id, 0.25),
        (3, 2, dets[1].distribution.obj_id, 0.0),
    ]
    assert all(np.array_equal(r.T_cam_obj, d.distribution.mode) for r, d in zip(rows, dets, strict=True))
    assert [r.score for r in rows] == [d.distribution.score for d in dets]
    assert [r.time for r in mode_estimates(dets, 1.5)] == [1.5, 1.5]
