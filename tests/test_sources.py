"""``eprogdr.sources``: the DistributionSource protocol, the simulator and a file as sources, and
``sceneopt`` taking any source without knowing which."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from eprogdr.bop.detections import Detection
from eprogdr.distribution import DetectionDistribution
from eprogdr.errors import InputError
from eprogdr.simulate import Simulator, SimulatorConfig, simulate_distributions
from eprogdr.sources import DistributionFile, DistributionSource
from sceneopt.pipeline import build_problems, distributions_from_source, optimize_scenes
from tests.sceneopt_fixtures import make_dataset


def _records(ds):
    for sid in ds.scene_ids("test"):
        scene = ds.scene("test", sid)
        for im_id in sorted(scene.images):
            yield scene.images[im_id]


def test_simulator_and_file_are_sources():
    ds = make_dataset({1: [1, 5]}, n_views=2)
    sim = Simulator(ds.models(), SimulatorConfig.preset("exact"), seed=0, image_size=ds.image_size)
    assert isinstance(sim, DistributionSource)
    assert isinstance(DistributionFile([]), DistributionSource)
    assert not isinstance(object(), DistributionSource)


def test_simulate_distributions_is_the_source_image_by_image():
    ds = make_dataset({1: [1, 5], 2: [6]}, n_views=2)
    cfg = SimulatorConfig.preset("realistic")
    a = simulate_distributions(ds, "test", cfg, seed=3)
    sim = Simulator(ds.models(), cfg, seed=3, image_size=ds.image_size)
    b = distributions_from_source(ds, "test", sim)
    assert len(a) == len(b) > 0
    for x, y in zip(a, b, strict=True):
        assert (x.scene_id, x.im_id, x.distribution.obj_id) == (y.scene_id, y.im_id, y.distribution.obj_id)
        np.testing.assert_array_equal(x.distribution.samples, y.distribution.samples)


def test_simulator_explains_given_detections():
    ds = make_dataset({1: [1, 5]}, n_views=2)
    sim = Simulator(ds.models(), SimulatorConfig.preset("exact"), seed=0, image_size=ds.image_size)
    rec = next(_records(ds))
    own = sim.distributions_for_image(rec, None)
    # The GT-based boxes as detections: each is explained at its own ground-truth instance.
    dets = [
        Detection(rec.scene_id, rec.im_id, d.distribution.obj_id, tuple(map(float, d.distribution.bbox)), 0.7)
        for d in own
    ]
    got = sim.distributions_for_image(rec, dets)
    assert [g.distribution.obj_id for g in got] == [d.obj_id for d in dets]
    for g, o in zip(got, own, strict=True):
        np.testing.assert_allclose(g.distribution.mode, o.distribution.mode, atol=1e-9)
        assert g.distribution.score == pytest.approx(0.7)
    # A box where nothing is: a distribution anyway (a false positive), in front of the camera.
    far = Detection(rec.scene_id, rec.im_id, dets[0].obj_id, (0.0, 0.0, 5.0, 5.0), 0.4)
    (fp,) = sim.distributions_for_image(rec, [far])
    assert fp.distribution.mode[2, 3] > 0
    with pytest.raises(InputError, match="passed for image"):
        sim.distributions_for_image(rec, [Detection(rec.scene_id, rec.im_id + 100, 1, (0, 0, 5, 5), 0.5)])


class _Recorder:
    """A source that is neither the simulator nor a file: it replays given distributions."""

    def __init__(self, dets: list[DetectionDistribution]) -> None:
        self.dets, self.calls = dets, []

    def distributions_for_image(self, record, detections):
        self.calls.append((record.scene_id, record.im_id, detections))
        return [d for d in self.dets if (d.scene_id, d.im_id) == (record.scene_id, record.im_id)]


def test_sceneopt_takes_any_source():
    ds = make_dataset({1: [1, 5]}, n_views=3)
    dets = simulate_distributions(ds, "test", SimulatorConfig.preset("exact"), seed=0)
    source = _Recorder(dets)
    got = distributions_from_source(ds, "test", source)
    assert len(source.calls) == 3 and all(c[2] is None for c in source.calls)
    problems, reports = build_problems(ds, "test", got)
    (solved,) = optimize_scenes(problems, reports)
    assert len(solved.estimate.objects) == 2
    with pytest.raises(TypeError, match="distributions_for_image"):
        distributions_from_source(ds, "test", object())


def test_distribution_file_selects_by_label():
    ds = make_dataset({1: [1, 5]}, n_views=2)
    dets = simulate_distributions(ds, "test", SimulatorConfig.preset("exact"), seed=0)
    rec = next(_records(ds))
    src = DistributionFile(dets)
    mine = [d for d in dets if (d.scene_id, d.im_id) == (rec.scene_id, rec.im_id)]
    assert src.distributions_for_image(rec, None) == mine
    only = src.distributions_for_image(rec, [Detection(rec.scene_id, rec.im_id, 5, (0, 0, 5, 5), 0.5)])
    assert [d.distribution.obj_id for d in only] == [5]


def test_import_sceneopt_loads_neither_gtsam_nor_rerun():
    code = (
        "import sys, sceneopt, sceneopt.pipeline, sceneopt.frontend.problems; "
        "print(sorted(m for m in ('gtsam', 'rerun') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    code = "import sceneopt; print(sceneopt.solve_scene.__module__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "sceneopt.graph.solver"


def test_the_estimator_is_a_source_given_the_boxes(tiny_multiview_dataset, tiny_checkpoints):
    # The source protocol is the swap between simulator and estimator, and there is one way
    # to estimate an image: the estimator as a source gives what `eprogdr predict` (predict_split) does.
    from eprogdr.bop.dataset import BopDataset
    from eprogdr.estimator import Estimator, EstimatorOptions
    from eprogdr.estimator.dataset_predict import ground_truth_detections, predict_split

    ds = BopDataset(tiny_multiview_dataset)
    est = Estimator.from_checkpoint(
        tiny_checkpoints["phase2"], options=EstimatorOptions(num_samples=16), models=ds.models()
    )
    assert isinstance(est, DistributionSource)
    boxes = [d for r in ds.images("test") if r.scene_id == 0 for d in ground_truth_detections(r, est.obj_ids)]
    got = distributions_from_source(ds, "test", est, scene_ids=[0], detections=boxes)
    ref = predict_split(est, ds, "test", boxes, use_depth=True).distributions
    assert len(got) == len(ref) > 0
    for a, b in zip(got, ref, strict=True):
        assert (a.scene_id, a.im_id, a.distribution.obj_id) == (b.scene_id, b.im_id, b.distribution.obj_id)
        np.testing.assert_allclose(a.distribution.mode, b.distribution.mode, atol=1e-9)
    with pytest.raises(InputError, match="needs detections"):
        distributions_from_source(ds, "test", est, scene_ids=[0])
