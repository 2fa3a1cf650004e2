"""Training RoIs: targets consistent with the crop geometry, symmetric canonical targets, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eprogdr.bop.dataset import BopDataset
from eprogdr.data.config import RoiDataConfig
from eprogdr.data.crop import CropBox
from eprogdr.data.object_geometry import NUM_REGIONS, farthest_point_sampling, object_geometries
from eprogdr.data.roi_dataset import RoiDataset, crop_inputs
from eprogdr.errors import InputError
from eprogdr.geometry import rotation_angle


@pytest.fixture(scope="module")
def roi_set(tiny_train_dataset):
    ds = BopDataset(tiny_train_dataset)
    models = ds.models()
    geoms = object_geometries(models, num_model_points=200)
    return RoiDataset(
        ds,
        "train_pbr",
        sorted(models),
        models,
        geoms,
        RoiDataConfig(min_px_visib=16),
        64,
        16,
        train=True,
        seed=1,
    )


def test_targets_reproject_onto_the_output_grid(roi_set):
    for i in range(0, len(roi_set), max(len(roi_set) // 6, 1)):
        x = roi_set[i]
        geo = roi_set.geometries[int(x["obj_id"])]
        hit = x["mask_amodal"].ravel() > 0
        assert hit.any()
        X = x["xyz"].reshape(3, -1).T[hit] * geo.bbox_size + geo.bbox_min
        T = x["T_cam_obj"].astype(np.float64)
        p = X @ T[:3, :3].T + T[:3, 3]
        uv = p[:, :2] / p[:, 2:] * np.diag(x["K"])[:2] + x["K"][:2, 2]
        # the renderer hits the surface along each output pixel's ray: reprojection is exact
        assert np.abs(uv - x["x2d"][hit]).max() < 1e-2
        assert np.all(x["mask_visib"] <= x["mask_amodal"])
        assert set(np.unique(x["region"][x["mask_amodal"] == 0])) <= {0}
        assert x["region"].max() <= NUM_REGIONS and (x["region"][x["mask_amodal"] > 0] > 0).all()


def test_site_targets_decode_to_the_translation(roi_set):
    from eprogdr.net.pose_decoding import site_to_translation

    x = roi_set[0]
    t = site_to_translation(
        *(
            torch.as_tensor(np.asarray(v, np.float64))[None]
            for v in (x["site"], x["center"], x["box_wh"], x["zoom"], x["K"])
        )
    )
    assert np.allclose(t.numpy()[0], x["T_cam_obj"][:3, 3], atol=1e-5)


def test_items_are_a_function_of_seed_epoch_and_index(roi_set):
    a, b, c = roi_set[(2, 3)], roi_set[(2, 3)], roi_set[(3, 3)]
    assert torch.equal(a["roi_img"], b["roi_img"]) and np.array_equal(a["center"], b["center"])
    assert not np.array_equal(a["center"], c["center"])  # another epoch, another DZI draw


def test_symmetric_targets_use_the_member_closest_to_the_allocentric_identity(roi_set):
    from eprogdr.net.pose_decoding import ray_rotation

    box = [i for i, it in enumerate(roi_set.items) if it.obj_id == 3]
    assert box, "the tiny dataset has the 3-flip box"
    x = roi_set[box[0]]
    T = x["T_cam_obj"].astype(np.float64)
    ray = ray_rotation(torch.from_numpy(T[None, :3, 3])).numpy()[0]
    syms = roi_set.geometries[3].symmetries
    angles = [rotation_angle(ray.T @ (T @ s)[:3, :3]) for s in syms]
    assert np.argmin(angles) == 0  # the target pose itself is the one nearest the identity


def test_crops_at_image_borders_are_zero_padded():
    rgb = np.full((60, 80, 3), 200, np.uint8)
    K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    out = crop_inputs(rgb, K, CropBox((2.0, 3.0), 30.0, (20.0, 20.0)), 32, 8)
    img = out["roi_img"]
    assert img.shape == (32, 32, 3) and img[0, 0].sum() == 0 and img[-1, -1].min() == 200
    assert out["x2d"].shape == (64, 2) and out["x2d"].min() < 0


def test_fps_spreads_points():
    pts = np.random.default_rng(0).random((500, 3))
    fps = farthest_point_sampling(pts, 16)
    d = np.linalg.norm(fps[:, None] - fps[None], axis=-1) + np.eye(16)
    rand = pts[:16]
    dr = np.linalg.norm(rand[:, None] - rand[None], axis=-1) + np.eye(16)
    assert d.min() > dr.min()


def test_a_split_without_usable_instances_is_refused(tiny_train_dataset):
    ds = BopDataset(tiny_train_dataset)
    models = ds.models()
    geoms = object_geometries(models, num_model_points=50)
    with pytest.raises(InputError, match="no training instance"):
        RoiDataset(ds, "train_pbr", sorted(models), models, geoms, RoiDataConfig(min_px_visib=10**9), 64, 16)
    with pytest.raises(InputError, match="have no model"):
        RoiDataset(ds, "train_pbr", [99], models, geoms, RoiDataConfig(), 64, 16)
