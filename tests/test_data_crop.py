"""RoI crop geometry: the output grid, the image → grid affine, crop intrinsics, DZI, box checks."""

from __future__ import annotations

import numpy as np
import pytest

from eprogdr.data.crop import (
    CropBox,
    check_box_in_image,
    crop_image,
    crop_intrinsics,
    dzi_crop,
    grid_points,
    image_to_grid,
    inference_crop,
)
from eprogdr.errors import InputError

CROP = CropBox(center=(101.3, 57.8), scale=48.0, box_wh=(30.0, 32.0))


def test_grid_points_are_the_pixel_centres_of_the_window():
    R = 8
    x2d = grid_points(CROP, R).reshape(R, R, 2)
    step = CROP.scale / R
    # independent formula: the window [c - s/2, c + s/2] cut into R cells, centres at half cells
    assert x2d[0, 0] == pytest.approx(
        [CROP.center[0] - CROP.scale / 2 + step / 2, CROP.center[1] - CROP.scale / 2 + step / 2]
    )
    assert np.allclose(np.diff(x2d[0, :, 0]), step) and np.allclose(np.diff(x2d[:, 0, 1]), step)
    assert x2d.reshape(-1, 2).mean(0) == pytest.approx(CROP.center)


def test_affine_maps_grid_points_onto_integer_grid_indices():
    R = 16
    A = image_to_grid(CROP, R)
    g = grid_points(CROP, R) @ A[:, :2].T + A[:, 2]
    vv, uu = np.mgrid[0:R, 0:R]
    assert np.allclose(g, np.stack([uu.ravel(), vv.ravel()], -1))


def test_crop_intrinsics_project_onto_the_grid():
    K = np.array([[500.0, 0, 80], [0, 510.0, 60], [0, 0, 1]])
    R = 16
    pts = np.array([[0.01, -0.02, 0.5], [-0.03, 0.01, 0.7]])
    uv = pts @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    A = image_to_grid(CROP, R)
    expected = uv @ A[:, :2].T + A[:, 2]
    g = pts @ crop_intrinsics(K, CROP, R).T
    assert np.allclose(g[:, :2] / g[:, 2:], expected)


def test_crop_image_samples_the_window_and_pads_outside_the_image():
    img = np.zeros((40, 60), np.uint8)
    img[10, 20] = 255
    # one output pixel per image pixel; grid pixel 4 has its centre at c + 0.5 (even window about c)
    crop = CropBox(center=(19.5, 9.5), scale=8.0, box_wh=(4.0, 4.0))
    out = crop_image(img, crop, 8)
    assert out[4, 4] == 255 and out.sum() == 255
    border = crop_image(np.full((40, 60), 7, np.uint8), CropBox((0.0, 0.0), 8.0, (4.0, 4.0)), 8)
    assert border[0, 0] == 0 and border[-1, -1] == 7  # outside the image: zeros


def test_test_crop_pads_and_clamps_to_the_image():
    c = inference_crop(np.array([10, 20, 30, 40]), (640, 480))
    assert c.center == (25.0, 40.0) and c.scale == 60.0 and c.box_wh == (30.0, 40.0)
    assert inference_crop(np.array([0, 0, 600, 470]), (640, 480)).scale == 640.0


def test_dzi_stays_in_its_ranges():
    rng = np.random.default_rng(0)
    for _ in range(200):
        c = dzi_crop(np.array([100, 100, 40, 20]), (640, 480), rng)
        assert abs(c.center[0] - 120) <= 0.25 * 40 + 1e-9 and abs(c.center[1] - 110) <= 0.25 * 20 + 1e-9
        assert 40 * 0.75 * 1.5 - 1e-9 <= c.scale <= 40 * 1.25 * 1.5 + 1e-9


@pytest.mark.parametrize(
    "box, message",
    [
        ((700, 10, 20, 20), "outside the 640x480 image"),
        ((-50, 10, 20, 20), "outside the 640x480 image"),
        ((10, 10, 0, 20), "positive width and height"),
        ((10, np.nan, 5, 20), "finite"),
    ],
)
def test_boxes_that_cannot_be_cropped_are_refused(box, message):
    with pytest.raises(InputError, match=message):
        check_box_in_image(np.array(box, dtype=float), (640, 480), field="detections[0].bbox")
