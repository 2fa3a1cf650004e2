"""Reading and writing BOP images: RGB/gray, 16-bit depth (metres inside), 0/255 masks.

Reading uses PIL because it raises on truncated PNG/JPEG files, where OpenCV returns a
partly grey image or ``None`` with only a warning. Writing uses PIL with a fixed PNG
compression level and no metadata, so the same array gives byte-identical files; writes
are atomic. Depth conversion (raw x depth_scale = mm) happens here and nowhere else.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image

from eprogdr.atomic_io import atomic_write_bytes
from eprogdr.errors import InputError

PNG_COMPRESS_LEVEL = 6
JPEG_QUALITY = 95
_DEPTH_MAX_RAW = 65535


def _open_loaded(path: Path) -> Image.Image:
    """Open and fully decode an image, closing the file even when decoding fails."""
    try:
        with Image.open(path) as im:
            im.load()
            return im.copy() if im.mode != "P" else im.convert("RGB")
    except FileNotFoundError:
        raise InputError("image file not found", path=path) from None
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        raise InputError(f"cannot decode the image (truncated or corrupt?): {e}", path=path) from None


def read_rgb(path: str | Path) -> np.ndarray:
    """Read an 8-bit colour or gray image as (H, W, 3) uint8; gray is repeated over 3 channels."""
    path = Path(path)
    im = _open_loaded(path)
    if im.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        raise InputError(f"expected an 8-bit colour or gray image, got PIL mode {im.mode!r}", path=path)
    if im.mode != "RGB":
        im = im.convert("RGB")
    return np.asarray(im, dtype=np.uint8).copy()


def read_depth(path: str | Path, depth_scale: float) -> np.ndarray:
    """Read a 16-bit depth image as (H, W) float32 metres (raw x depth_scale = mm; 0 = no depth)."""
    path = Path(path)
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise InputError(
            f"expected a positive depth_scale, got {depth_scale!r}", path=path, field="depth_scale"
        )
    im = _open_loaded(path)
    raw = np.asarray(im)
    if raw.ndim != 2 or not (np.issubdtype(raw.dtype, np.integer) or raw.dtype == np.float32):
        raise InputError(
            f"expected a single-channel 16-bit depth image, got PIL mode {im.mode!r} shape {raw.shape}",
            path=path,
        )
    return (raw.astype(np.float64) * (float(depth_scale) / 1000.0)).astype(np.float32)


def read_mask(path: str | Path) -> np.ndarray:
    """Read a mask image (0 = background, anything else = object) as (H, W) bool."""
    path = Path(path)
    im = _open_loaded(path)
    arr = np.asarray(im)
    if arr.ndim == 3:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise InputError(f"expected a single-channel mask image, got shape {arr.shape}", path=path)
    return arr > 0


def _encode(im: Image.Image, path: Path) -> bytes:
    buf = io.BytesIO()
    suffix = path.suffix.lower()
    if suffix == ".png":
        im.save(buf, format="PNG", compress_level=PNG_COMPRESS_LEVEL, optimize=False)
    elif suffix in (".jpg", ".jpeg"):
        im.save(buf, format="JPEG", quality=JPEG_QUALITY, subsampling=0)
    elif suffix in (".tif", ".tiff"):
        im.save(buf, format="TIFF")
    else:
        raise InputError(f"unsupported image suffix {path.suffix!r} (expected .png, .jpg or .tif)", path=path)
    return buf.getvalue()


def write_rgb(path: str | Path, img: np.ndarray) -> None:
    """Write (H, W, 3) or (H, W) uint8 as PNG or JPEG (chosen by the suffix), atomically."""
    path = Path(path)
    img = np.asarray(img)
    if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise InputError(
            f"expected a (H, W, 3) or (H, W) uint8 image, got {img.dtype} {img.shape}", path=path, field="img"
        )
    im = Image.fromarray(np.ascontiguousarray(img))
    atomic_write_bytes(path, _encode(im, path))


def write_depth(path: str | Path, depth_m: np.ndarray, depth_scale: float) -> None:
    """Write (H, W) depth in metres as a 16-bit PNG: raw = round(depth_mm / depth_scale).

    0 means no depth. Negative, non-finite or too large values (raw > 65535) raise InputError.
    """
    path = Path(path)
    depth_m = np.asarray(depth_m, dtype=np.float64)
    if depth_m.ndim != 2:
        raise InputError(f"expected (H, W) depth, got shape {depth_m.shape}", path=path, field="depth_m")
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise InputError(
            f"expected a positive depth_scale, got {depth_scale!r}", path=path, field="depth_scale"
        )
    if not np.all(np.isfinite(depth_m)):
        raise InputError("depth has non-finite values (use 0 for missing depth)", path=path, field="depth_m")
    raw = np.rint(depth_m * (1000.0 / float(depth_scale)))
    if raw.size and (raw.min() < 0 or raw.max() > _DEPTH_MAX_RAW):
        max_m = _DEPTH_MAX_RAW * float(depth_scale) / 1000.0
        raise InputError(
            f"depth out of range [0, {max_m:g}] m for depth_scale {depth_scale:g} "
            f"(got {depth_m.min():g} .. {depth_m.max():g} m)",
            path=path,
            field="depth_m",
        )
    im = Image.fromarray(raw.astype(np.uint16))
    atomic_write_bytes(path, _encode(im, path))


def write_mask(path: str | Path, mask: np.ndarray) -> None:
    """Write an (H, W) boolean mask as an 8-bit PNG of 0/255, atomically."""
    path = Path(path)
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise InputError(f"expected an (H, W) mask, got shape {mask.shape}", path=path, field="mask")
    im = Image.fromarray(np.where(mask.astype(bool), 255, 0).astype(np.uint8))
    atomic_write_bytes(path, _encode(im, path))


def read_image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) from the image header only; the pixels are not decoded."""
    path = Path(path)
    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except FileNotFoundError:
        raise InputError("image file not found", path=path) from None
    except (OSError, SyntaxError, ValueError) as e:
        raise InputError(f"cannot read the image header: {e}", path=path) from None
