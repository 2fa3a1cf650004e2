"""BopDataset reading, scene writers round trips, laziness and validation of scene files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from eprogdr.bop import (
    BopDataset,
    Camera,
    GTInfo,
    GTInstance,
    compute_test_targets,
    load_depth,
    load_mask,
    load_rgb,
    read_scene_camera,
    read_scene_gt,
    read_user_mesh,
    write_depth,
    write_mask,
    write_models,
    write_rgb,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
    write_test_targets,
)
from eprogdr.bop import TestTarget as Target
from eprogdr.errors import InputError
from eprogdr.geometry import invert_pose, make_pose, so3_exp

W, H = 32, 24


def _pose(rng: np.random.Generator) -> np.ndarray:
    return make_pose(so3_exp(rng.normal(size=3)), rng.uniform([-0.2, -0.2, 0.5], [0.2, 0.2, 1.5]))


def _K() -> np.ndarray:
    return np.array([[50.0, 0.0, W / 2 - 0.5], [0.0, 52.0, H / 2 - 0.5], [0.0, 0.0, 1.0]])


def build_dataset(root: Path, images: bool = True) -> dict:
    """Write a 2-scene test split, models and targets with the package's writers; return the truth."""
    rng = np.random.default_rng(0)
    root.mkdir(parents=True, exist_ok=True)
    box = trimesh.creation.box((0.1, 0.06, 0.04))
    m1 = load_user_mesh_from(box, root / "src1.ply", 1, symmetries_discrete=[np.diag([-1.0, -1.0, 1.0, 1.0])])
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.08, sections=16)
    m2 = load_user_mesh_from(
        cyl, root / "src2.ply", 2, symmetries_continuous=[(np.array([0, 0, 1.0]), np.zeros(3))]
    )
    write_models(root / "models", [m1, m2])
    truth: dict = {"cams": {}, "gt": {}}
    for scene_id in (1, 3):
        sdir = root / "test" / f"{scene_id:06d}"
        cams = {}
        gts = {}
        for im_id in (0, 2, 5):
            cams[im_id] = Camera(K=_K(), depth_scale=0.1, T_world_cam=_pose(rng))
            insts = []
            for gt_id, obj_id in enumerate((1, 2, 1)):
                vf = [0.9, 0.05, 0.5][gt_id]
                info = GTInfo((1, 2, 10, 8), (2, 3, 5, 4), 80, 70, int(80 * vf), vf)
                insts.append(GTInstance(gt_id, obj_id, _pose(rng), info))
            gts[im_id] = insts
            if images:
                write_rgb(sdir / "rgb" / f"{im_id:06d}.png", rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
                write_depth(sdir / "depth" / f"{im_id:06d}.png", rng.uniform(0.5, 2.0, (H, W)), 0.1)
                for g in insts:
                    for kind in ("mask", "mask_visib"):
                        write_mask(sdir / kind / f"{im_id:06d}_{g.gt_id:06d}.png", rng.random((H, W)) > 0.5)
        write_scene_camera(sdir / "scene_camera.json", cams)
        write_scene_gt(sdir / "scene_gt.json", gts)
        write_scene_gt_info(sdir / "scene_gt_info.json", gts)
        truth["cams"][scene_id] = cams
        truth["gt"][scene_id] = gts
    by_image = {(s, i): g for s, per in truth["gt"].items() for i, g in per.items()}
    write_test_targets(root / "test_targets_bop19.json", compute_test_targets(by_image))
    return truth


def load_user_mesh_from(mesh: trimesh.Trimesh, path: Path, obj_id: int, **kw):
    mesh.export(path)
    return read_user_mesh(path, obj_id, **kw)


@pytest.fixture
def dataset(tmp_path: Path) -> tuple[Path, dict]:
    return tmp_path, build_dataset(tmp_path)


def test_structure_and_round_trip(dataset):
    root, truth = dataset
    ds = BopDataset(root)
    assert ds.splits() == ["test"]
    assert ds.scene_ids("test") == [1, 3]
    for scene_id in (1, 3):
        scene = ds.scene("test", scene_id)
        assert sorted(scene.images) == [0, 2, 5]
        for im_id, rec in scene.images.items():
            cam = truth["cams"][scene_id][im_id]
            np.testing.assert_allclose(rec.camera.K, cam.K, rtol=0, atol=1e-12)
            assert rec.camera.depth_scale == 0.1
            np.testing.assert_allclose(rec.camera.T_world_cam, cam.T_world_cam, rtol=0, atol=1e-9)
            want = truth["gt"][scene_id][im_id]
            assert [g.gt_id for g in rec.gt] == [0, 1, 2]
            for g, w in zip(rec.gt, want, strict=True):
                assert g.obj_id == w.obj_id
                np.testing.assert_allclose(g.T_cam_obj, w.T_cam_obj, rtol=0, atol=1e-9)
                assert g.info == w.info
            assert rec.rgb_path == root / "test" / f"{scene_id:06d}" / "rgb" / f"{im_id:06d}.png"
            assert rec.mask_visib_paths[2].name == f"{im_id:06d}_000002.png"
    assert ds.scene("test", 1) is ds.scene("test", 1)  # cached
    assert len(list(ds.images("test"))) == 6
    assert ds.image("test", 3, 5).im_id == 5


def test_writers_are_deterministic(tmp_path):
    build_dataset(tmp_path / "a", images=True)
    build_dataset(tmp_path / "b", images=True)
    files_a = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    assert files_a == files_b
    for rel in files_a:
        if rel.suffix == ".ply" and rel.parts[0] != "models":
            continue  # trimesh's own export of the source meshes
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


def test_files_look_like_bop(dataset):
    root, _ = dataset
    text = (root / "test" / "000001" / "scene_gt.json").read_text()
    lines = text.splitlines()
    assert lines[0] == "{" and lines[-1] == "}" and lines[1].startswith('  "0": [{"cam_R_m2c": [')
    cam = json.loads((root / "test" / "000001" / "scene_camera.json").read_text())
    assert set(cam["0"]) == {"cam_K", "depth_scale", "cam_R_w2c", "cam_t_w2c"}
    # cam_t_w2c is in mm: the test poses are 0.5..1.5 m away
    assert 100 < np.linalg.norm(cam["0"]["cam_t_w2c"]) < 5000


def test_images_load_in_metres(dataset):
    root, _ = dataset
    ds = BopDataset(root)
    rec = ds.image("test", 1, 2)
    assert load_rgb(rec).shape == (H, W, 3)
    depth = load_depth(rec)
    assert depth.dtype == np.float32 and depth.shape == (H, W)
    assert 0.49 < depth.min() and depth.max() < 2.01
    assert load_mask(rec, 1).dtype == bool and load_mask(rec, 1, visible=False).shape == (H, W)
    assert ds.image_size(rec) == (W, H)


def test_models_and_targets(dataset):
    root, _ = dataset
    ds = BopDataset(root)
    models = ds.models()
    assert sorted(models) == [1, 2]
    assert ds.models() is models
    assert ds.eval_models() is models  # no models_eval/: falls back to models/
    np.testing.assert_allclose(models[1].diameter, np.sqrt(0.1**2 + 0.06**2 + 0.04**2), rtol=1e-6)
    targets = ds.test_targets()
    # per image: obj 1 has gts 0 (0.9) and 2 (0.5) -> 2; obj 2 has visib 0.05 < 0.1 -> no target
    assert len(targets) == 6
    assert all(t.obj_id == 1 and t.inst_count == 2 for t in targets)
    assert targets[0] == Target(1, 0, 1, 2)


def test_eval_models_preferred(dataset):
    root, _ = dataset
    ds = BopDataset(root)
    m = ds.models()[1]
    write_models(root / "models_eval", [m])
    assert sorted(BopDataset(root).eval_models()) == [1]


def test_compute_test_targets_threshold():
    info = lambda v: GTInfo((0, 0, 1, 1), (0, 0, 1, 1), 10, 10, int(10 * v), v)  # noqa: E731
    gts = [
        GTInstance(0, 5, np.eye(4), info(0.1)),
        GTInstance(1, 5, np.eye(4), info(0.0999)),
        GTInstance(2, 7, np.eye(4), info(1.0)),
    ]
    assert compute_test_targets({(0, 3): gts}) == [Target(0, 3, 5, 1), Target(0, 3, 7, 1)]
    assert compute_test_targets({(0, 3): gts}, min_visib_fract=0.5) == [Target(0, 3, 7, 1)]
    with pytest.raises(InputError, match="info"):
        compute_test_targets({(0, 3): [GTInstance(0, 5, np.eye(4))]})


def test_lazy_open_without_images(tmp_path):
    build_dataset(tmp_path, images=False)
    (tmp_path / "test" / "000001" / "rgb").mkdir()
    ds = BopDataset(tmp_path)
    scene = ds.scene("test", 1)  # opens and parses without any image
    rec = scene.images[0]
    assert rec.rgb_path == tmp_path / "test" / "000001" / "rgb" / "000000.png"
    assert rec.depth_path is None and rec.mask_paths == {}
    with pytest.raises(InputError, match=r"000000\.png.*not found"):
        load_rgb(rec)
    with pytest.raises(InputError, match="no depth/ folder"):
        load_depth(rec)
    with pytest.raises(InputError, match="no mask_visib for gt_id 0"):
        load_mask(rec, 0)
    with pytest.raises(InputError, match="no rgb/ or gray/ folder"):
        load_rgb(ds.image("test", 3, 0))


def test_opening_reads_nothing(tmp_path):
    build_dataset(tmp_path, images=False)
    (tmp_path / "test" / "000001" / "scene_camera.json").write_text("{ broken")
    ds = BopDataset(tmp_path)  # does not parse any scene
    assert ds.scene_ids("test") == [1, 3]
    assert len(ds.scene("test", 3).images) == 3
    with pytest.raises(InputError, match=r"scene_camera\.json.*malformed JSON"):
        ds.scene("test", 1)


def test_jpg_and_gray_resolution(tmp_path):
    build_dataset(tmp_path, images=False)
    sdir = tmp_path / "test" / "000001"
    write_rgb(sdir / "gray" / "000002.jpg", np.full((H, W), 77, np.uint8))
    rec = BopDataset(tmp_path).image("test", 1, 2)
    assert rec.rgb_path == sdir / "gray" / "000002.jpg"
    rgb = load_rgb(rec)
    assert rgb.shape == (H, W, 3) and np.all(np.abs(rgb.astype(int) - 77) <= 1)


# --------------------------------------------------------------------------------- bad input


def _scene(tmp_path: Path) -> Path:
    build_dataset(tmp_path, images=False)
    return tmp_path / "test" / "000001"


def _edit(path: Path, fn) -> None:
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_missing_scene_camera(tmp_path):
    sdir = _scene(tmp_path)
    (sdir / "scene_camera.json").unlink()
    with pytest.raises(
        InputError, match=r"000001/scene_camera\.json: scene folder has no scene_camera\.json"
    ):
        BopDataset(tmp_path).scene("test", 1)


@pytest.mark.parametrize(
    "value, detail",
    [
        ([1.0] * 8, "expected 9 finite numbers"),
        ([1, 0, 0, 0, 1, 0, 0, 0, "x"], "expected 9 finite numbers"),
        ([1, 0, 0, 0, 1, 0, 0, 0, float("nan")], "non-finite"),
        ([1, 0, 0, 0, 1, 0, 0, 0, 1.01], "not a rotation matrix"),
        ([1, 0, 0, 0, 1, 0, 0, 0, -1], "reflection"),
    ],
)
def test_bad_cam_R_m2c(tmp_path, value, detail):
    sdir = _scene(tmp_path)
    # json.dumps writes NaN as the non-JSON token NaN, which the loader rejects by name.
    _edit(sdir / "scene_gt.json", lambda d: d["2"][1].update(cam_R_m2c=value))
    with pytest.raises(InputError) as e:
        BopDataset(tmp_path).scene("test", 1)
    msg = str(e.value)
    if "nan" in repr(value):
        assert "scene_gt.json: non-finite number 'NaN'" in msg
    else:
        assert "scene_gt.json: cam_R_m2c: im_id 2, gt 1: " in msg and detail in msg


def test_rotation_with_six_decimals_is_accepted(tmp_path):
    sdir = _scene(tmp_path)
    _edit(
        sdir / "scene_gt.json",
        lambda d: d["0"][0].update(cam_R_m2c=[round(v, 6) for v in d["0"][0]["cam_R_m2c"]]),
    )
    BopDataset(tmp_path).scene("test", 1)


def test_bad_cam_t_m2c(tmp_path):
    sdir = _scene(tmp_path)
    _edit(sdir / "scene_gt.json", lambda d: d["5"][0].update(cam_t_m2c=[1.0, 2.0]))
    with pytest.raises(
        InputError, match=r"scene_gt\.json: cam_t_m2c: im_id 5, gt 0: expected 3 finite numbers"
    ):
        BopDataset(tmp_path).scene("test", 1)


def test_missing_gt_field(tmp_path):
    sdir = _scene(tmp_path)
    _edit(sdir / "scene_gt.json", lambda d: d["5"][2].pop("obj_id"))
    with pytest.raises(InputError, match=r"scene_gt\.json: obj_id: im_id 5, gt 2: missing"):
        BopDataset(tmp_path).scene("test", 1)


def test_placeholder_gt_is_skipped(tmp_path):
    sdir = _scene(tmp_path)
    _edit(sdir / "scene_gt.json", lambda d: d["2"][1].update(cam_t_m2c=[-1, -1, -1], cam_R_m2c=[-1] * 9))
    rec = BopDataset(tmp_path).image("test", 1, 2)
    assert [g.gt_id for g in rec.gt] == [0, 2]
    assert rec.gt[1].info.visib_fract == 0.5  # info still indexed by the original gt_id
    assert sorted(rec.mask_paths) == []  # no mask folder in this dataset


def test_unknown_obj_id(tmp_path):
    sdir = _scene(tmp_path)
    _edit(sdir / "scene_gt.json", lambda d: d["0"][1].update(obj_id=9))
    with pytest.raises(InputError) as e:
        BopDataset(tmp_path).scene("test", 1)
    msg = str(e.value)
    assert "scene_gt.json: obj_id: im_id 0, gt 1: obj_id 9 is not in models_info" in msg
    assert "models_info.json" in msg
    # without a models folder nothing can be checked
    import shutil

    shutil.rmtree(tmp_path / "models")
    assert BopDataset(tmp_path).image("test", 1, 0).gt[1].obj_id == 9


def test_cam_K_and_cam_model(tmp_path):
    sdir = _scene(tmp_path)
    _edit(sdir / "scene_camera.json", lambda d: d["2"].update(cam_model={"projection_params": [1, 2, 3]}))
    with pytest.raises(
        InputError, match=r"scene_camera\.json: cam_model: im_id 2: has both cam_K and cam_model"
    ):
        BopDataset(tmp_path).scene("test", 1)


@pytest.mark.parametrize(
    "edit, pattern",
    [
        (lambda e: e.pop("cam_K"), r"cam_K: im_id 0: missing"),
        (lambda e: e.update(cam_K=[1, 0, 0, 0, 1, 0, 0, 0]), r"cam_K: im_id 0: expected 9 finite numbers"),
        (lambda e: e.update(cam_K=[1, 0, 0, 0, 1, 0, 0, 1, 1]), r"cam_K: im_id 0: expected fx, fy > 0"),
        (lambda e: e.pop("cam_t_w2c"), r"cam_t_w2c: im_id 0: cam_R_w2c and cam_t_w2c must be given together"),
        (
            lambda e: e.update(cam_R_w2c=[2, 0, 0, 0, 1, 0, 0, 0, 1]),
            r"cam_R_w2c: im_id 0: not a rotation matrix",
        ),
        (lambda e: e.update(depth_scale=-1), r"depth_scale: im_id 0: expected a positive number"),
    ],
)
def test_bad_scene_camera(tmp_path, edit, pattern):
    sdir = _scene(tmp_path)
    _edit(sdir / "scene_camera.json", lambda d: edit(d["0"]))
    with pytest.raises(InputError, match=r"scene_camera\.json: " + pattern):
        BopDataset(tmp_path).scene("test", 1)


def test_w2c_inverse(tmp_path):
    R = so3_exp(np.array([0.1, -0.4, 0.3]))
    t_mm = np.array([10.0, -200.0, 900.0])
    path = tmp_path / "scene_camera.json"
    path.write_text(
        json.dumps(
            {
                "0": {
                    "cam_K": _K().reshape(-1).tolist(),
                    "depth_scale": 1.0,
                    "cam_R_w2c": R.reshape(-1).tolist(),
                    "cam_t_w2c": t_mm.tolist(),
                }
            }
        )
    )
    cam = read_scene_camera(path)[0]
    np.testing.assert_allclose(cam.T_world_cam, invert_pose(make_pose(R, t_mm / 1000)), atol=1e-12)
    world_pt = np.array([0.1, 0.2, 0.3])
    cam_pt = R @ world_pt + t_mm / 1000  # BOP: x_cam = R_w2c x_world + t_w2c
    np.testing.assert_allclose(
        cam.T_world_cam[:3, :3] @ cam_pt + cam.T_world_cam[:3, 3], world_pt, atol=1e-12
    )


def test_gt_info_length_mismatch(tmp_path):
    sdir = _scene(tmp_path)
    _edit(sdir / "scene_gt_info.json", lambda d: d["5"].pop())
    with pytest.raises(
        InputError, match=r"scene_gt_info\.json: im_id 5: 2 entries, but scene_gt\.json has 3"
    ):
        BopDataset(tmp_path).scene("test", 1)


def test_gt_info_bad_field(tmp_path):
    sdir = _scene(tmp_path)
    _edit(sdir / "scene_gt_info.json", lambda d: d["5"][1].update(visib_fract="a lot"))
    with pytest.raises(
        InputError, match=r"scene_gt_info\.json: visib_fract: im_id 5, gt 1: expected a finite"
    ):
        BopDataset(tmp_path).scene("test", 1)


def test_gt_for_unknown_image(tmp_path):
    sdir = _scene(tmp_path)
    _edit(sdir / "scene_gt.json", lambda d: d.update({"7": d["0"]}))
    _edit(sdir / "scene_gt_info.json", lambda d: d.update({"7": d["0"]}))
    with pytest.raises(InputError, match=r"scene_gt\.json: im_id 7 has no entry in scene_camera\.json"):
        BopDataset(tmp_path).scene("test", 1)


def test_bad_paths(tmp_path):
    with pytest.raises(InputError, match="expected a BOP dataset folder"):
        BopDataset(tmp_path / "nope")
    build_dataset(tmp_path, images=False)
    ds = BopDataset(tmp_path)
    with pytest.raises(InputError, match=r"no split folder 'train'.*\['test'\]"):
        ds.scene_ids("train")
    with pytest.raises(InputError, match="no scene 2 in split 'test'"):
        ds.scene("test", 2)
    with pytest.raises(InputError, match="no im_id 1 in scene 1"):
        ds.image("test", 1, 1)
    with pytest.raises(InputError, match=r"test_targets_bop24\.json: file not found"):
        ds.test_targets("test_targets_bop24.json")


def test_bad_test_targets(tmp_path):
    build_dataset(tmp_path, images=False)
    _edit(tmp_path / "test_targets_bop19.json", lambda d: d[3].pop("inst_count"))
    with pytest.raises(InputError, match=r"test_targets_bop19\.json: inst_count: entry 3: missing"):
        BopDataset(tmp_path).test_targets()


def test_writer_rejects_bad_input(tmp_path):
    bad_R = make_pose(np.diag([1.0, 1.0, 1.1]), np.zeros(3))
    with pytest.raises(
        InputError,
        match=r"scene_gt\.json: T_cam_obj: im_id 0, gt 0: not a rigid transform: its rotation block",
    ):
        write_scene_gt(tmp_path / "scene_gt.json", {0: [GTInstance(0, 1, bad_R)]})
    with pytest.raises(InputError, match=r"gt_id: im_id 0: gt_ids must be 0..1"):
        write_scene_gt(
            tmp_path / "scene_gt.json", {0: [GTInstance(0, 1, np.eye(4)), GTInstance(2, 1, np.eye(4))]}
        )
    with pytest.raises(
        InputError, match=r"scene_gt_info\.json: info: im_id 0, gt 0: GTInstance.info is None"
    ):
        write_scene_gt_info(tmp_path / "scene_gt_info.json", {0: [GTInstance(0, 1, np.eye(4))]})
    with pytest.raises(InputError, match="listed twice"):
        write_test_targets(tmp_path / "t.json", [Target(0, 0, 1, 1), Target(0, 0, 1, 2)])
    assert not (tmp_path / "scene_gt.json").exists() and not (tmp_path / "t.json").exists()


def test_read_scene_gt_standalone(tmp_path):
    path = tmp_path / "scene_gt.json"
    # A hand-written file in the toolkit's layout (ints, 6 decimals).
    path.write_text(
        '{\n  "3": [{"cam_R_m2c": [1, 0, 0, 0, 0, -1, 0, 1, 0], "cam_t_m2c": [10.5, -20, 700.25], '
        '"obj_id": 4}]\n}'
    )
    gt = read_scene_gt(path)
    np.testing.assert_allclose(gt[3][0].T_cam_obj[:3, 3], [0.0105, -0.02, 0.70025], atol=1e-15)
    assert gt[3][0].info is None and gt[3][0].obj_id == 4


def test_parsing_a_scene_decodes_no_image(dataset, monkeypatch):
    root, _ = dataset
    import PIL.Image

    def refuse(*args, **kwargs):
        raise AssertionError("an image was opened")

    monkeypatch.setattr(PIL.Image, "open", refuse)
    ds = BopDataset(root)
    assert ds.splits() == ["test"]
    records = list(ds.images("test"))
    assert len(records) == 6 and all(r.rgb_path.is_file() for r in records)
    with pytest.raises(AssertionError, match="an image was opened"):
        load_rgb(records[0])


def test_depth_needs_depth_scale(dataset):
    root, _ = dataset
    _edit(root / "test" / "000001" / "scene_camera.json", lambda d: d["2"].pop("depth_scale"))
    rec = BopDataset(root).image("test", 1, 2)
    assert rec.camera.depth_scale is None
    with pytest.raises(
        InputError, match=r"000002\.png: depth_scale: scene 1 im_id 2: scene_camera\.json gives no"
    ):
        load_depth(rec)
