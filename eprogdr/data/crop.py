"""Zoomed-in RoI crops (GDRNPP's dynamic zoom-in, DZI) and their geometry.

A crop is a square window of side ``s`` pixels centred on ``c`` in the full image, resampled to
``input_res``² for the network and to ``output_res``² for its dense outputs. Coordinates follow
OpenCV and BOP (and the project's renderer): pixel centres at integer coordinates. Output pixel
(u, v) (integer index, 0-based) has its centre at image coordinate

    x2D(u, v) = c + ((u, v) + 0.5 − output_res / 2) · s / output_res,

so the output grid tiles the window exactly; the same affine map resamples the input crop and
the dense training targets (OpenCV ``warpAffine``: linear for colour, nearest for labels). The
crop intrinsics K' (GDRNPP's ``get_K_crop_resize``) map camera points onto the output grid:
K' = A·K with A the image → output-grid affine.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from eprogdr.errors import InputError


@dataclass(frozen=True)
class CropBox:
    """One square crop: centre (x, y) and side ``scale`` in image pixels; ``box_wh`` the unpadded box size."""

    center: tuple[float, float]
    scale: float
    box_wh: tuple[float, float]


def inference_crop(bbox_xywh: np.ndarray, image_wh: tuple[int, int], pad: float = 1.5) -> CropBox:
    """The inference crop of a detection box: centred on it, side pad · max(w, h), at most max(W, H)."""
    x, y, w, h = (float(v) for v in bbox_xywh)
    s = min(max(w, h) * pad, float(max(image_wh)))
    return CropBox((x + 0.5 * w, y + 0.5 * h), max(s, 1.0), (max(w, 1.0), max(h, 1.0)))


def dzi_crop(
    bbox_xywh: np.ndarray,
    image_wh: tuple[int, int],
    rng: np.random.Generator,
    *,
    pad: float = 1.5,
    shift: float = 0.25,
    scale: float = 0.25,
) -> CropBox:
    """GDRNPP's uniform DZI: centre + (w, h)·U(−shift, shift)², side max(w, h)·(1 + U(−scale, scale))·pad."""
    x, y, w, h = (float(v) for v in bbox_xywh)
    du, dv = rng.uniform(-shift, shift, size=2)
    ds = rng.uniform(-scale, scale)
    s = min(max(w, h) * (1.0 + ds) * pad, float(max(image_wh)))
    return CropBox((x + 0.5 * w + du * w, y + 0.5 * h + dv * h), max(s, 1.0), (max(w, 1.0), max(h, 1.0)))


def image_to_grid(crop: CropBox, res: int) -> np.ndarray:
    """(2, 3) affine taking image coordinates to the ``res``² grid of ``crop``: the inverse of x2D(u, v)."""
    k = res / crop.scale
    cx, cy = crop.center
    return np.array([[k, 0.0, res / 2 - 0.5 - k * cx], [0.0, k, res / 2 - 0.5 - k * cy]], dtype=np.float64)


def crop_image(img: np.ndarray, crop: CropBox, res: int, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """(res, res, ...) resampling of ``img`` (H, W, ...) over the crop window; zeros outside the image."""
    return cv2.warpAffine(
        img,
        image_to_grid(crop, res),
        (res, res),
        flags=interpolation,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def grid_points(crop: CropBox, res: int) -> np.ndarray:
    """(res², 2) image pixel coordinates x2D of the output grid's pixel centres, row-major (v, then u)."""
    step = crop.scale / res
    offs = (np.arange(res, dtype=np.float64) + 0.5 - res / 2) * step
    u = crop.center[0] + offs
    v = crop.center[1] + offs
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], axis=-1)


def crop_intrinsics(K: np.ndarray, crop: CropBox, res: int) -> np.ndarray:
    """K' (3, 3): intrinsics of a virtual camera whose image is the ``res``² crop grid."""
    A = np.vstack([image_to_grid(crop, res), [0.0, 0.0, 1.0]])
    return A @ np.asarray(K, dtype=np.float64)


def check_box_in_image(bbox_xywh: np.ndarray, image_wh: tuple[int, int], field: str = "bbox") -> None:
    """Refuse a box that does not overlap the image or has no area (a detection cannot be cropped)."""
    x, y, w, h = (float(v) for v in bbox_xywh)
    W, H = image_wh
    if not np.all(np.isfinite([x, y, w, h])) or w <= 0 or h <= 0:
        raise InputError(
            f"expected a finite box with positive width and height, got {[x, y, w, h]}", field=field
        )
    if x >= W or y >= H or x + w <= 0 or y + h <= 0:
        raise InputError(f"box {[x, y, w, h]} lies outside the {W}x{H} image", field=field)
