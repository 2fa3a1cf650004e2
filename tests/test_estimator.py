"""The per-view estimator: the PoseDistribution contract, batching, borders, bad input, and a predict file
that goes straight into ``sceneopt optimize``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from eprogdr.bop.dataset import BopDataset, load_depth, load_rgb
from eprogdr.bop.detections import Detection
from eprogdr.bop.results import read_results_csv
from eprogdr.checkpoints.io import load_checkpoint, save_checkpoint
from eprogdr.cli import app as eprogdr_app
from eprogdr.data.crop import inference_crop
from eprogdr.distribution import PoseDistribution, load_distributions
from eprogdr.errors import InputError
from eprogdr.estimator import DEMO, Estimator, EstimatorOptions, resolve_checkpoint
from eprogdr.estimator.dataset_predict import ground_truth_detections
from eprogdr.estimator.depth_refine import depth_refine_translation
from eprogdr.pnp.config import PnPConfig
from eprogdr.pnp.distribution import log_density_at
from eprogdr.render import RenderInstance, render_depth, render_scene
from eprogdr.sources import DistributionSource

runner = CliRunner()


@pytest.fixture(scope="module")
def dataset(tiny_multiview_dataset):
    return BopDataset(tiny_multiview_dataset)


@pytest.fixture(scope="module")
def estimator(tiny_checkpoints, dataset):
    return Estimator.from_checkpoint(
        tiny_checkpoints["phase2"],
        device="cpu",
        models=dataset.models(),
        options=EstimatorOptions(num_samples=32),
    )


def _image(dataset):
    rec = dataset.image("test", 0, 0)
    return rec, load_rgb(rec), ground_truth_detections(rec)


def test_several_detections_give_one_distribution_each(estimator, dataset):
    rec, img, dets = _image(dataset)
    assert len(dets) >= 3
    dists = estimator.predict(img, rec.camera.K, dets)
    assert len(dists) == len(dets)
    # None only where the (barely trained) network's correspondences give no valid pose
    valid = [(i, d) for i, d in enumerate(dists) if d is not None]
    assert len(valid) >= len(dets) // 2
    for i, d in valid:
        assert isinstance(d, PoseDistribution)  # its constructor checks the whole contract
        assert d.obj_id == dets[i].obj_id and d.num_samples == 32 and np.allclose(d.bbox, dets[i].bbox)
    # batched over detections: the same result one at a time
    i = valid[0][0]
    one = estimator.predict(img, rec.camera.K, dets[i : i + 1])[0]
    assert np.allclose(one.mode, dists[i].mode, atol=1e-4)


def test_no_detection_gives_an_empty_list(estimator, dataset):
    rec, img, _ = _image(dataset)
    assert estimator.predict(img, rec.camera.K, []) == []


def test_crops_at_image_borders_work(estimator, dataset):
    rec, img, dets = _image(dataset)
    H, W = img.shape[:2]
    border = [
        Detection(0, 0, dets[0].obj_id, (-15.0, -10.0, 40.0, 35.0), 0.9),
        Detection(0, 0, dets[0].obj_id, (W - 20.0, H - 25.0, 60.0, 60.0), 0.8),
    ]
    assert len(estimator.predict(img, rec.camera.K, border)) == 2


def test_bad_input_gets_a_clear_error(estimator, dataset):
    rec, img, dets = _image(dataset)
    H, W = img.shape[:2]
    with pytest.raises(InputError, match=r"detections\[1\].bbox: box .* lies outside the 160x120 image"):
        estimator.predict(
            img, rec.camera.K, [dets[0], Detection(0, 0, dets[0].obj_id, (W + 5.0, 10, 20, 20), 1)]
        )
    with pytest.raises(
        InputError, match="principal point .* outside the middle half of the 80x60 image: the intrinsics are"
    ):
        estimator.predict(img[::2, ::2].copy(), rec.camera.K, dets)
    with pytest.raises(
        InputError, match=r"obj_id 2 is not one the checkpoint was trained for \(\[1, 3, 5, 6\]\)"
    ):
        estimator.predict(img, rec.camera.K, [Detection(0, 0, 2, (10.0, 10, 20, 20), 1)])
    with pytest.raises(InputError, match="expected the image's size"):
        estimator.predict(img, rec.camera.K, dets, depth=np.zeros((10, 10)))


def test_a_checkpoint_for_other_objects_is_refused(estimator, dataset):
    from eprogdr.synth.objects import demo_object

    with pytest.raises(InputError, match=r"trained for objects \[1, 3, 5, 6\], the models are \[1, 2\]"):
        estimator.check_models({1: demo_object(1), 2: demo_object(2)})
    models = dict(dataset.models())
    scaled = demo_object(1)
    mesh = scaled.mesh.copy()
    mesh.apply_scale(1000.0)  # the same mesh in millimetres
    from eprogdr.bop.records import ObjectModel

    models[1] = ObjectModel(
        1,
        mesh,
        scaled.diameter * 1000,
        scaled.bbox_min * 1000,
        scaled.bbox_size * 1000,
        scaled.symmetries_discrete,
    )
    with pytest.raises(
        InputError,
        match=r"object 1: model box \[139.0, 50.0, 130.0\] m, the checkpoint.s \[0.139, 0.05, 0.13\] m "
        r"\(another mesh, or other units\)",
    ):
        estimator.check_models(models)


def test_the_estimator_is_a_distribution_source(estimator, dataset):
    assert isinstance(estimator, DistributionSource)
    rec, _, dets = _image(dataset)
    out = estimator.distributions_for_image(rec, dets)
    n_valid = sum(d is not None for d in estimator.predict(load_rgb(rec), rec.camera.K, dets))
    assert [(d.scene_id, d.im_id) for d in out] == [(0, 0)] * n_valid


def test_depth_refinement_recovers_the_depth_and_says_how_sure_it_is():
    mesh = trimesh.creation.box(extents=(0.06, 0.05, 0.04))
    K = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    T_true = np.eye(4)
    T_true[:3, 3] = [0.02, -0.01, 0.5]
    depth = render_depth(mesh, T_true, K, 160, 120)
    T_est = T_true.copy()
    T_est[:3, 3] *= 1.08  # 4 cm too far along the ray, as a monocular depth error
    x, y = np.nonzero(depth.T)
    crop = inference_crop(np.array([x.min(), y.min(), x.max() - x.min(), y.max() - y.min()]), (160, 120))
    from eprogdr.data.crop import crop_intrinsics

    R = 16
    xyz = render_scene([RenderInstance(mesh, T_true, 0)], crop_intrinsics(K, crop, R), R, R, amodal=False).xyz
    xyz = xyz.transpose(2, 0, 1)
    ref = depth_refine_translation(T_est, mesh, depth, K, crop, xyz, np.ones((R, R)), res=R)
    assert np.linalg.norm(T_est[:3, 3] + ref.dt - T_true[:3, 3]) < 0.004
    # the exact mesh at the right rotation: the residuals are zero, the floor is the measurement's sigma
    assert ref.sigma == 0.005
    tilted = T_est.copy()
    tilted[:3, :3] = Rotation.from_euler("x", 40, degrees=True).as_matrix()
    ref_tilted = depth_refine_translation(tilted, mesh, depth, K, crop, xyz, np.ones((R, R)), res=R)
    assert ref_tilted.sigma > 0.005  # a wrong rotation: the surfaces disagree, the depth is less sure
    empty = depth_refine_translation(T_est, mesh, np.zeros_like(depth), K, crop, xyz, np.ones((R, R)), res=R)
    assert np.array_equal(empty.dt, np.zeros(3)) and empty.sigma == np.inf


def test_with_depth_the_samples_are_conditioned_on_it_not_moved_with_the_mode(estimator, dataset):
    rec, _, dets = _image(dataset)
    rgb, depth = load_rgb(rec), load_depth(rec)
    mono = estimator.predict(rgb, rec.camera.K, dets)
    fused = estimator.predict(rgb, rec.camera.K, dets, depth)
    pairs = [(a, b) for a, b in zip(mono, fused, strict=True) if a is not None and b is not None]
    assert pairs
    def depth_sd(d):
        w, z = np.exp(d.log_weights), d.samples[:, 2, 3]
        return float(np.sqrt(np.sum(w * (z - np.sum(w * z)) ** 2)))

    for _, b in pairs:
        # image and depth together never spread over metres (the image alone is bounded by its box's
        # depth range only; with 32 samples its weighted spread can also collapse onto one sample)
        assert depth_sd(b) < 0.1
        assert b.cost_at_mode >= 0 and np.isfinite(b.log_density).any()


def test_without_depth_the_samples_stay_in_front_of_the_camera_and_agree_with_the_mode(estimator, dataset):
    # the tiny checkpoint is a network that barely sees: the case whose flat-prior samples ran to metres
    rec, rgb, dets = _image(dataset)
    dists = estimator.predict(rgb, rec.camera.K, dets)
    rng = estimator.depth_range(dets, torch.tensor(rec.camera.K)[None].expand(len(dets), 3, 3))
    checked = 0
    for i, d in enumerate(dists):
        if d is None:
            continue
        w, z = np.exp(d.log_weights), d.samples[:, 2, 3]
        lo, hi = float(rng.z_min[i]), float(rng.z_max[i])
        assert np.sum(w[(z < lo) | (z > hi)]) == 0.0 and lo > 0
        assert lo <= d.mode[2, 3] <= hi
        order = np.argsort(z)
        cdf = np.cumsum(w[order])
        q05, q50 = z[order][np.searchsorted(cdf, 0.05)], z[order][np.searchsorted(cdf, 0.5)]
        q95 = z[order][min(np.searchsorted(cdf, 0.95), len(z) - 1)]
        assert q05 <= d.mode[2, 3] <= q95 or abs(d.mode[2, 3] - q50) < 0.1 * hi
        checked += 1
    assert checked


def test_predict_writes_a_file_that_sceneopt_optimize_takes(
    tiny_checkpoints, tiny_multiview_dataset, tmp_path
):
    from sceneopt.cli import app as sceneopt_app

    out, results = tmp_path / "dists.npz", tmp_path / "results.csv"
    r = runner.invoke(
        eprogdr_app,
        [
            "predict",
            "--dataset",
            str(tiny_multiview_dataset),
            "--split",
            "test",
            "--estimator",
            str(tiny_checkpoints["phase2"]),
            "--gt-boxes",
            "--out",
            str(out),
            "--results",
            str(results),
            "--samples",
            "16",
        ],
    )
    assert r.exit_code == 0, r.output
    dists = load_distributions(out)
    est = read_results_csv(results)
    assert len(dists) == len(est) > 0 and all(e.time > 0 for e in est)
    r = runner.invoke(
        sceneopt_app,
        [
            "optimize",
            "--dataset",
            str(tiny_multiview_dataset),
            "--split",
            "test",
            "--distributions",
            str(out),
            "--out",
            str(tmp_path / "fused"),
            "--no-rrd",
        ],
    )
    assert r.exit_code == 0, r.output
    assert (tmp_path / "fused" / "results.csv").is_file()
    # an existing output is refused without --overwrite
    r = runner.invoke(
        eprogdr_app,
        [
            "predict",
            "--dataset",
            str(tiny_multiview_dataset),
            "--checkpoint",
            str(tiny_checkpoints["phase2"]),
            "--out",
            str(out),
        ],
    )
    assert r.exit_code == 2 and "exists; pass --overwrite" in r.output


def test_predict_refuses_a_checkpoint_for_other_objects(tiny_checkpoints, tmp_path):
    from eprogdr.synth import SynthConfig, generate_dataset

    other = generate_dataset(
        tmp_path / "other",
        SynthConfig(split="test", n_scenes=1, views=1, width=96, height=72, object_ids=(2,)),
        show_progress=False,
    )
    r = runner.invoke(
        eprogdr_app,
        [
            "predict",
            "--dataset",
            str(other),
            "--checkpoint",
            str(tiny_checkpoints["phase2"]),
            "--out",
            str(tmp_path / "d.npz"),
        ],
    )
    assert r.exit_code == 2 and "trained for objects [1, 3, 5, 6], the models are [2]" in r.output


def test_the_demo_checkpoint_loads_by_name():
    est = Estimator.from_checkpoint(DEMO, device="cpu")
    assert est.obj_ids == (1, 2, 3, 4, 5, 6) and est.models is not None
    assert all(p.dtype == torch.float32 for p in est.model.parameters())


# ------------------------------------------------------------------------ inputs refused up front, named


def test_a_box_off_the_image_names_the_image_file(estimator, dataset):
    rec, img, dets = _image(dataset)
    off = [dets[0], Detection(0, 0, dets[0].obj_id, (500.0, 10, 20, 20), 1)]
    with pytest.raises(InputError) as e:
        estimator.predict(img, rec.camera.K, off, image_path=rec.rgb_path)
    assert str(e.value) == (
        f"{rec.rgb_path}: detections[1].bbox: box [500.0, 10.0, 20.0, 20.0] lies outside the 160x120 image"
    )


def test_predict_split_refuses_a_box_off_its_image_before_any_work(estimator, dataset, monkeypatch, tmp_path):
    from eprogdr.estimator.dataset_predict import predict_split

    called = []
    monkeypatch.setattr(estimator, "_predict_chunk", lambda *a, **k: called.append(1) or [])
    rec = dataset.image("test", 1, 2)  # the last image of the split: every other one comes first
    dets = [d for r in dataset.images("test") for d in ground_truth_detections(r)]
    dets.append(Detection(1, 2, dets[0].obj_id, (10.0, 500.0, 20, 20), 1))
    source = tmp_path / "dets.json"
    with pytest.raises(InputError) as e:
        predict_split(estimator, dataset, "test", dets, source=source)
    k = len(ground_truth_detections(rec))
    assert str(e.value) == (
        f"{source}: detections[{k}].bbox: scene 1 im_id 2 ({rec.rgb_path.name}): "
        "box [10.0, 500.0, 20.0, 20.0] lies outside the 160x120 image"
    )
    assert called == []


def test_predict_split_refuses_intrinsics_of_another_image_size_naming_scene_camera(estimator, dataset):
    from eprogdr.bop.records import Camera, ImageRecord
    from eprogdr.estimator.dataset_predict import predict_split

    rec, _, dets = _image(dataset)
    K = rec.camera.K.copy()
    K[0, 2] = 10.0

    class OneImage:
        def images(self, split):
            camera = Camera(K=K)
            return iter([ImageRecord(scene_id=0, im_id=0, camera=camera, gt=rec.gt, rgb_path=rec.rgb_path)])

    with pytest.raises(InputError) as e:
        predict_split(estimator, OneImage(), "test", dets)
    assert str(e.value).startswith(
        f"{rec.rgb_path.parent.parent / 'scene_camera.json'}: cam_K: scene 0 im_id 0: principal point (10, "
    )


def test_predict_ticks_after_each_batch_of_boxes(tiny_checkpoints, dataset):
    est = Estimator.from_checkpoint(
        tiny_checkpoints["phase2"], device="cpu", options=EstimatorOptions(num_samples=8, max_batch=2)
    )
    rec, img, dets = _image(dataset)
    dets = (dets * 3)[:5]
    ticks = []
    out = est.predict(img, rec.camera.K, dets, on_batch=lambda done, total: ticks.append((done, total)))
    assert len(out) == 5 and ticks == [(2, 5), (4, 5), (5, 5)]


# ------------------------------------------------------------------------ depth in the wrong unit


def test_depth_in_millimetres_is_refused_naming_the_unit(estimator, dataset):
    rec, img, dets = _image(dataset)
    depth = load_depth(rec)
    assert len(estimator.predict(img, rec.camera.K, dets, depth)) == len(dets)  # metres: accepted
    for scale, unit in ((1000.0, "millimetres"), (100.0, "centimetres")):
        with pytest.raises(InputError) as e:
            estimator.predict(img, rec.camera.K, dets, depth * scale, image_path=rec.rgb_path)
        msg = str(e.value)
        assert msg.startswith(f"{rec.rgb_path}: depth: depth looks like {unit}") and msg.endswith(
            "depth must be metres"
        )
    with pytest.raises(InputError, match=r"depth: expected finite depths >= 0 in metres"):
        estimator.predict(img, rec.camera.K, dets, -depth)


def test_depth_checked_against_the_boxes_not_only_in_absolute_terms(estimator, dataset):
    # 20x too far: every reading still plausible for some scene (< 50 m), but not for these boxes
    rec, img, dets = _image(dataset)
    depth = load_depth(rec) * 20.0
    from eprogdr.bop.images import PLAUSIBLE_DEPTH_M, median_depth

    assert median_depth(depth) < PLAUSIBLE_DEPTH_M[1]
    with pytest.raises(InputError, match=r"depth looks like .*times the farthest objects of their size"):
        estimator.predict(img, rec.camera.K, dets, depth)


# ------------------------------------------------------------------------ devices


@pytest.mark.parametrize(
    ("device", "message"),
    [
        ("cuda", r"--device: 'cuda': this machine has no CUDA GPU \(it has: cpu\)"),
        ("cuda:1", r"--device: 'cuda:1': this machine has no CUDA GPU"),
        ("meta", r"--device: 'meta' holds no data and cannot run a network \(this machine has: cpu\)"),
        ("bogus", r"--device: unknown device 'bogus' \(this machine has: cpu\)"),
        ("", r"--device: expected a device name"),
    ],
)
def test_a_device_this_machine_lacks_is_one_line_naming_those_it_has(monkeypatch, device, message):
    from eprogdr.detector import Detector
    from eprogdr.devices import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 0)
    with pytest.raises(InputError, match=message) as e:
        resolve_device(device)
    assert e.value.field == "--device"
    with pytest.raises(InputError, match=message):
        Estimator.from_checkpoint(DEMO, device=device)
    with pytest.raises(InputError, match=message):
        Detector.from_checkpoint("demo", device=device)


def test_a_device_that_exists_is_taken():
    from eprogdr.devices import resolve_device

    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(None).type == ("cuda" if torch.cuda.is_available() else "cpu")
    if torch.cuda.is_available():
        assert resolve_device("cuda").type == "cuda"
        with pytest.raises(InputError, match="CUDA GPU"):
            resolve_device(f"cuda:{torch.cuda.device_count()}")


def test_the_temperature_scales_the_covariance_and_keeps_the_mode(dataset):
    # exp(-cost / T): the Laplace covariance is T times the trained one; without depth the mode is the
    # same pose (the Huber threshold scales with the weights, so the cost is exactly divided by T). The
    # demo network: the tiny one's weights are so small that the solver's damping (eps I) shows.
    rec, img, dets = _image(dataset)

    def predict(t):
        opts = EstimatorOptions(num_samples=32, temperature=t)
        est = Estimator.from_checkpoint(DEMO, device="cpu", options=opts)
        return est.predict(img, rec.camera.K, dets)

    one, half = predict(1.0), predict(0.5)
    pairs = [(a, b) for a, b in zip(one, half, strict=True) if a is not None and b is not None]
    assert pairs
    for a, b in pairs:
        np.testing.assert_allclose(b.mode, a.mode, atol=1e-5)
        np.testing.assert_allclose(b.covariance, 0.5 * a.covariance, rtol=1e-3)
    for bad in (0.0, -1.0, float("nan"), True):
        with pytest.raises(InputError, match="temperature"):
            EstimatorOptions(temperature=bad)


def test_the_checkpoints_huber_threshold_is_the_cost_the_samples_follow(dataset, tmp_path):
    # A checkpoint trained with pnp.relative_delta carries it to inference: the densities of the
    # samples differ as the cost under that threshold says (here 10⁶: the plain Gaussian cost), not as
    # EPro-PnP's default 0.1 would.
    ck = load_checkpoint(resolve_checkpoint(DEMO))
    assert Estimator.from_checkpoint(DEMO, device="cpu").pnp == PnPConfig(**ck["config"]["pnp"])
    ck["config"]["pnp"] = {"relative_delta": 1e6}
    path = tmp_path / "gaussian.pt"
    save_checkpoint(path, ck)
    est = Estimator.from_checkpoint(path, device="cpu", options=EstimatorOptions(num_samples=32))
    assert est.pnp == PnPConfig(relative_delta=1e6)
    rec, img, dets = _image(dataset)
    dists = est.predict(img, rec.camera.K, dets)
    keep = [i for i, d in enumerate(dists) if d is not None]
    assert keep
    dets = [dets[i] for i in keep]
    out, batch, _ = est.forward(img, rec.camera.K, dets)
    samples = torch.as_tensor(np.stack([dists[i].samples for i in keep], axis=1), dtype=torch.float64)
    logd = np.stack([dists[i].log_density for i in keep], axis=1)  # (K, B)
    zero = torch.zeros(len(keep), dtype=torch.float64)

    def relative(a):  # log densities relative to each RoI's first sample: log Ẑ cancels
        return a - a[:1]

    errors = {}
    for delta in (1e6, 0.1):
        f = log_density_at(samples, out.x3d, out.x2d, out.w2d, batch["K"], zero,
                           n_train_points=est.n_train_points, relative_delta=delta,
                           depth_range=est.depth_range(dets, batch["K"])).numpy()
        errors[delta] = float(np.max(np.abs(relative(f) - relative(logd))))
    assert errors[1e6] < 1e-3 < errors[0.1]
    ck["config"]["pnp"] = {"relative_delta": 0.0}
    save_checkpoint(path, ck)
    with pytest.raises(InputError, match=r"config\.pnp\.relative_delta"):
        Estimator.from_checkpoint(path, device="cpu")
