"""Image sets: a BOP scene folder or a plain folder with cameras.json, validated with clear errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from eprogdr.bop.dataset import BopDataset
from eprogdr.errors import InputError
from sceneopt.inputs.images import load_image_set, write_cameras_json


@pytest.fixture(scope="module")
def scene_dir(tiny_multiview_dataset):
    return tiny_multiview_dataset / "test" / "000000"


def plain_folder(scene_dir, root, *, poses=True, sigma=False):
    """The scene's images copied to ``root`` with a cameras.json (K, and T_world_cam when ``poses``)."""
    ds = BopDataset(scene_dir.parent.parent)
    scene = ds.scene("test", 0)
    root.mkdir(parents=True, exist_ok=True)
    entries = {}
    for im_id, rec in sorted(scene.images.items()):
        name = f"view_{im_id}.png"
        shutil.copy(rec.rgb_path, root / name)
        e = {"K": rec.camera.K}
        if poses:
            e["T_world_cam"] = rec.camera.T_world_cam
            if sigma:
                e["T_world_cam_sigma"] = {"rotation_deg": 0.5, "translation_m": 0.005}
        entries[name] = e
    write_cameras_json(root / "cameras.json", entries)
    return root


def test_bop_scene_folder(scene_dir):
    s = load_image_set(scene_dir)
    assert s.kind == "bop" and s.scene_id == 0 and s.split == "test"
    assert s.im_ids == sorted(BopDataset(scene_dir.parent.parent).scene("test", 0).images)
    assert s.has_ground_truth and s.all_cameras_posed
    assert s.dataset_root == scene_dir.parent.parent
    assert all(r.depth_path is not None for r in s.records.values())


def test_plain_folder_with_poses_and_uncertainty(scene_dir, tmp_path):
    root = plain_folder(scene_dir, tmp_path / "imgs", sigma=True)
    s = load_image_set(root)
    ref = load_image_set(scene_dir)
    assert s.kind == "folder" and s.scene_id == 0 and not s.has_ground_truth and s.all_cameras_posed
    assert [s.names[i] for i in s.im_ids] == [f"view_{i}.png" for i in ref.im_ids]
    for i in s.im_ids:
        np.testing.assert_allclose(s.records[i].camera.T_world_cam, ref.records[i].camera.T_world_cam)
        np.testing.assert_allclose(np.diag(s.camera_covariances[i])[3:], [0.005**2] * 3)


def test_shared_intrinsics_and_no_poses(scene_dir, tmp_path):
    root = plain_folder(scene_dir, tmp_path / "imgs", poses=False)
    doc = json.loads((root / "cameras.json").read_text())
    K = doc["images"]["view_0.png"].pop("K")
    doc["K"] = K
    (root / "cameras.json").write_text(json.dumps(doc))
    s = load_image_set(root)
    assert not s.all_cameras_posed
    np.testing.assert_allclose(s.records[0].camera.K, np.array(K))


def test_empty_folder(tmp_path):
    with pytest.raises(InputError, match=r"IMAGES: no images: expected a BOP scene folder"):
        load_image_set(tmp_path)


def test_images_without_cameras_json(scene_dir, tmp_path):
    root = plain_folder(scene_dir, tmp_path / "imgs")
    (root / "cameras.json").unlink()
    with pytest.raises(InputError, match=r"cameras.json: has 3 image\(s\) but no cameras.json"):
        load_image_set(root)


def test_image_without_entry(scene_dir, tmp_path):
    root = plain_folder(scene_dir, tmp_path / "imgs")
    shutil.copy(root / "view_0.png", root / "extra.png")
    with pytest.raises(InputError, match=r"cameras.json: images.extra.png: image extra.png has no entry"):
        load_image_set(root)


def test_bop_image_without_entry(scene_dir, tmp_path):
    copy = tmp_path / "ds" / "test" / "000000"
    shutil.copytree(scene_dir, copy)
    shutil.copy(copy / "rgb" / "000000.png", copy / "rgb" / "000099.png")
    with pytest.raises(InputError, match=r"scene_camera.json: image rgb/000099.png has no entry"):
        load_image_set(copy)


def test_corrupt_image(scene_dir, tmp_path):
    root = plain_folder(scene_dir, tmp_path / "imgs")
    data = (root / "view_1.png").read_bytes()
    (root / "view_1.png").write_bytes(data[: len(data) // 3])
    with pytest.raises(InputError, match=r"view_1.png: cannot decode the image"):
        load_image_set(root)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda e: e.pop("K"), r"images.view_0.png: missing \(3x3 intrinsics"),
        (lambda e: e.update(K=[1, 2, 3]), r"K: images.view_0.png: expected 9 finite numbers"),
        (
            lambda e: e.update(K=[[100, 0, 80, 0], [100, 60], [0, 0, 1]]),
            r"K: images.view_0.png: expected 3 rows of 3 numbers, got rows of \[4, 2, 3\]",
        ),
        (
            lambda e: e.update(K=[[100, 1e12, 80], [0, 100, 60], [0, 0, 1]]),
            r"K: images.view_0.png: skew K\[0,1\] = 1e\+12 is more than 0.1 f_x",
        ),
        (
            lambda e: e.update(T_world_cam=(2 * np.eye(4)).tolist()),
            r"T_world_cam: images.view_0.png: not a rigid transform",
        ),
        (lambda e: e.update(depth="d.png"), r"depth: images.view_0.png: depth file .*d.png not found"),
        (lambda e: e.update(colour=1), r"colour: images.view_0.png: unknown key 'colour'"),
        (
            lambda e: e.update(T_world_cam_sigma={"rotation_deg": 1}),
            r"T_world_cam_sigma: images.view_0.png: expected",
        ),
    ],
)
def test_bad_entries_name_the_field(scene_dir, tmp_path, edit, message):
    root = plain_folder(scene_dir, tmp_path / "imgs")
    doc = json.loads((root / "cameras.json").read_text())
    edit(doc["images"]["view_0.png"])
    (root / "cameras.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=message):
        load_image_set(root)


def test_principal_point_of_another_image_size(scene_dir, tmp_path):
    root = plain_folder(scene_dir, tmp_path / "imgs")
    doc = json.loads((root / "cameras.json").read_text())
    doc["images"]["view_0.png"]["K"] = [[100, 0, 900], [0, 100, 60], [0, 0, 1]]
    (root / "cameras.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"K: view_0.png: principal point \(900, 60\) lies outside"):
        load_image_set(root)


def test_principal_point_at_10_px_is_refused_when_loaded_not_after_the_detect_stage(scene_dir, tmp_path):
    # inside the image, but outside its middle half: the estimator refused it only after detection
    root = plain_folder(scene_dir, tmp_path / "imgs")
    doc = json.loads((root / "cameras.json").read_text())
    doc["images"]["view_1.png"]["K"] = [[100, 0, 10], [0, 100, 60], [0, 0, 1]]
    (root / "cameras.json").write_text(json.dumps(doc))
    with pytest.raises(InputError) as e:
        load_image_set(root, decode=False)
    assert str(e.value) == (
        f"{root / 'cameras.json'}: K: view_1.png: principal point (10, 60) lies outside the middle half of "
        "the 160x120 image: the intrinsics are for another image size"
    )


@pytest.fixture(scope="module")
def demo_estimator():
    from eprogdr.estimator import DEMO, Estimator

    return Estimator.from_checkpoint(DEMO, device="cpu")


_INTRINSICS = {
    "centred": [[100, 0, 80], [0, 100, 60], [0, 0, 1]],
    "principal point at 10 px": [[100, 0, 10], [0, 100, 60], [0, 0, 1]],
    "principal point at 0.3 W": [[100, 0, 48], [0, 100, 60], [0, 0, 1]],
    "principal point at 0.2 W": [[100, 0, 32], [0, 100, 60], [0, 0, 1]],
    "principal point at 0.8 H": [[100, 0, 80], [0, 100, 96], [0, 0, 1]],
    "principal point outside": [[100, 0, 900], [0, 100, 60], [0, 0, 1]],
    "fx 1e300": [[1e300, 0, 80], [0, 100, 60], [0, 0, 1]],
    "fx 1e-300": [[1e-300, 0, 80], [0, 100, 60], [0, 0, 1]],
    "skew 1e12": [[100, 1e12, 80], [0, 100, 60], [0, 0, 1]],
    "small skew": [[100, 0.5, 80], [0, 100, 60], [0, 0, 1]],
    "K[1,0] not 0": [[100, 0, 80], [3, 100, 60], [0, 0, 1]],
    "last row": [[100, 0, 80], [0, 100, 60], [0, 0.1, 1]],
}


@pytest.mark.parametrize("name", sorted(_INTRINSICS))
def test_the_image_loader_and_the_estimator_agree_on_intrinsics(scene_dir, tmp_path, demo_estimator, name):
    """One rule (eprogdr.geometry.check_intrinsics): what one accepts the other accepts, so `sceneopt run`
    never fails after its detect stage on intrinsics it loaded."""
    from eprogdr.bop.images import read_rgb

    K = _INTRINSICS[name]
    root = plain_folder(scene_dir, tmp_path / "imgs", poses=False)
    doc = json.loads((root / "cameras.json").read_text())
    for entry in doc["images"].values():
        entry["K"] = K
    (root / "cameras.json").write_text(json.dumps(doc))
    try:
        load_image_set(root)
        loaded = True
    except InputError as e:
        loaded, loader_error = False, e
    try:
        assert demo_estimator.predict(read_rgb(root / "view_0.png"), np.array(K, dtype=float), []) == []
        estimated = True
    except InputError as e:
        estimated, estimator_error = False, e
    assert loaded == estimated
    if not loaded:
        assert loader_error.detail.split(": ", 1)[1] == estimator_error.detail  # the same words, too
    assert loaded == (name in {"centred", "principal point at 0.3 W", "small skew"})


def test_bop_scene_depth_scale_of_another_unit_is_refused_when_loaded(scene_dir, tmp_path):
    copy = tmp_path / "ds" / "test" / "000000"
    shutil.copytree(scene_dir, copy)
    doc = json.loads((copy / "scene_camera.json").read_text())
    first = sorted(doc, key=int)[0]
    scale = doc[first]["depth_scale"]
    doc[first]["depth_scale"] = scale * 1000
    (copy / "scene_camera.json").write_text(json.dumps(doc))
    with pytest.raises(InputError) as e:
        load_image_set(copy)
    msg = str(e.value)
    name = f"rgb/{int(first):06d}.png"
    head = f"{copy / 'scene_camera.json'}: depth_scale: {name}: with depth_scale {scale * 1000:g}"
    assert msg.startswith(head)
    assert f"raw depth x depth_scale must be millimetres (depth_scale {scale:g}?)" in msg
