"""BOP image reading/writing: RGB/gray, 16-bit depth in metres, masks, corrupt files."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from eprogdr.bop.images import (
    read_depth,
    read_image_size,
    read_mask,
    read_rgb,
    write_depth,
    write_mask,
    write_rgb,
)
from eprogdr.errors import InputError

H, W = 24, 32


def test_rgb_png_round_trip_exact(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    write_rgb(tmp_path / "a.png", img)
    np.testing.assert_array_equal(read_rgb(tmp_path / "a.png"), img)


def test_rgb_jpg_round_trip_close(tmp_path):
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.stack([xx * 8, yy * 10, np.full_like(xx, 128)], -1).astype(
        np.uint8
    )  # smooth: JPEG is near-exact
    write_rgb(tmp_path / "a.jpg", img)
    with Image.open(tmp_path / "a.jpg") as im:
        assert im.format == "JPEG"
    back = read_rgb(tmp_path / "a.jpg")
    assert back.shape == (H, W, 3) and np.abs(back.astype(int) - img).mean() < 2.0


def test_gray_becomes_three_channels(tmp_path):
    gray = np.random.default_rng(0).integers(0, 256, (H, W), dtype=np.uint8)
    write_rgb(tmp_path / "g.png", gray)
    rgb = read_rgb(tmp_path / "g.png")
    assert rgb.shape == (H, W, 3)
    for c in range(3):
        np.testing.assert_array_equal(rgb[..., c], gray)


@pytest.mark.parametrize("depth_scale", [1.0, 0.1])
def test_depth_round_trip(tmp_path, depth_scale):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 6.0, (H, W))
    depth[0, :5] = 0.0
    write_depth(tmp_path / "d.png", depth, depth_scale)
    with Image.open(tmp_path / "d.png") as im:
        assert im.mode.startswith("I;16")
    back = read_depth(tmp_path / "d.png", depth_scale)
    assert back.dtype == np.float32 and back.shape == (H, W)
    # rounding to the raw unit (depth_scale mm) loses at most half a unit, plus float32 rounding
    step_m = depth_scale / 1000.0
    assert np.abs(back - depth).max() <= 0.5 * step_m + 1e-6
    assert np.all(back[0, :5] == 0.0)


def test_depth_raw_units(tmp_path):
    write_depth(tmp_path / "d.png", np.array([[1.23449, 0.0]]), 0.1)
    with Image.open(tmp_path / "d.png") as im:
        raw = np.asarray(im)
    assert raw.dtype == np.uint16 and raw.tolist() == [[12345, 0]]  # raw x 0.1 = mm


def test_depth_out_of_range(tmp_path):
    with pytest.raises(InputError, match=r"d\.png: depth_m: depth out of range \[0, 65\.535\] m"):
        write_depth(tmp_path / "d.png", np.full((2, 2), 70.0), 1.0)
    with pytest.raises(InputError, match="depth_m: depth out of range"):
        write_depth(tmp_path / "d.png", np.full((2, 2), -0.01), 1.0)
    with pytest.raises(InputError, match="depth_m: depth has non-finite values"):
        write_depth(tmp_path / "d.png", np.full((2, 2), np.inf), 1.0)
    with pytest.raises(InputError, match="depth_scale: expected a positive depth_scale"):
        write_depth(tmp_path / "d.png", np.ones((2, 2)), 0.0)
    assert not (tmp_path / "d.png").exists()


def test_mask_round_trip(tmp_path):
    mask = np.random.default_rng(0).random((H, W)) > 0.5
    write_mask(tmp_path / "m.png", mask)
    with Image.open(tmp_path / "m.png") as im:
        raw = np.asarray(im)
    assert raw.dtype == np.uint8 and set(np.unique(raw).tolist()) == {0, 255}
    back = read_mask(tmp_path / "m.png")
    assert back.dtype == bool
    np.testing.assert_array_equal(back, mask)


def test_writes_are_deterministic(tmp_path):
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 2.0, (H, W))
    for name in ("a", "b"):
        write_rgb(tmp_path / f"{name}.png", img)
        write_rgb(tmp_path / f"{name}.jpg", img)
        write_depth(tmp_path / f"{name}_d.png", depth, 0.1)
        write_mask(tmp_path / f"{name}_m.png", depth > 1.0)
    for suffix in (".png", ".jpg", "_d.png", "_m.png"):
        assert (tmp_path / f"a{suffix}").read_bytes() == (tmp_path / f"b{suffix}").read_bytes()


@pytest.mark.parametrize("reader", ["rgb", "depth", "mask"])
def test_truncated_png_is_an_input_error(tmp_path, reader):
    path = tmp_path / "cut.png"
    write_depth(path, np.random.default_rng(0).uniform(0.5, 2.0, (64, 64)), 1.0)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    read = {"rgb": read_rgb, "depth": lambda p: read_depth(p, 1.0), "mask": read_mask}[reader]
    with pytest.raises(InputError, match=r"cut\.png: cannot decode the image \(truncated or corrupt\?\)"):
        read(path)


def test_truncated_jpg_is_an_input_error(tmp_path):
    path = tmp_path / "cut.jpg"
    write_rgb(path, np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"cut\.jpg: cannot decode"):
        read_rgb(path)


def test_missing_and_wrong_kind(tmp_path):
    with pytest.raises(InputError, match=r"nope\.png: image file not found"):
        read_rgb(tmp_path / "nope.png")
    write_depth(tmp_path / "d.png", np.ones((4, 4)), 1.0)
    with pytest.raises(InputError, match=r"d\.png: expected an 8-bit colour or gray image"):
        read_rgb(tmp_path / "d.png")
    write_rgb(tmp_path / "c.png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(InputError, match=r"c\.png: expected a single-channel 16-bit depth image"):
        read_depth(tmp_path / "c.png", 1.0)
    with pytest.raises(InputError, match=r"x\.bmp: unsupported image suffix"):
        write_rgb(tmp_path / "x.bmp", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(InputError, match="img: expected a .* uint8 image"):
        write_rgb(tmp_path / "x.png", np.zeros((4, 4, 3), np.float32))


def test_image_size_reads_header_only(tmp_path):
    path = tmp_path / "a.png"
    write_rgb(path, np.zeros((H, W, 3), np.uint8))
    data = path.read_bytes()
    path.write_bytes(data[:100])  # header intact, pixel data gone: the size is still known
    assert read_image_size(path) == (W, H)
    with pytest.raises(InputError, match="image file not found"):
        read_image_size(tmp_path / "none.png")
