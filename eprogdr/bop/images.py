"""Reading and writing BOP images: RGB/gray, 16-bit depth (metres inside), 0/255 masks.

Reading uses PIL because it raises on truncated PNG/JPEG files, where OpenCV returns a
partly grey image or ``None`` with only a warning. Writing uses PIL with a fixed PNG
compression level and no metadata, so the same array gives byte-identical files; writes
are atomic. Depth conversion (raw x depth_scale = mm) happens here and nowhere else, and so does the
check that a depth image is in metres (:func:`check_depth_metres`).

EXIF orientation: an image whose EXIF orientation tag is not 1 (a phone photo stored sideways, to be
shown rotated) is **refused**, not rotated: its intrinsics may be those of the stored pixels or of the
rotated view, and guessing wrong would put every pose off. Rotate the pixels and drop the tag (e.g.
``PIL.ImageOps.exif_transpose``), then give K for the upright image.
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
_EXIF_ORIENTATION = 0x0112
_ORIENTATIONS = {
    2: "mirrored",
    3: "rotated 180°",
    4: "flipped upside down",
    5: "mirrored and rotated 90°",
    6: "rotated 90°",
    7: "mirrored and rotated 270°",
    8: "rotated 270°",
}
PLAUSIBLE_DEPTH_M = (0.01, 50.0)
"""The range of the median reading of a depth image in metres: beyond it the depth is in another unit
(millimetres give 100 to 10 000 "metres" for objects at 0.1 to 10 m)."""
_UNITS = {"millimetres": 1e3, "centimetres": 1e2, "tenths of a millimetre": 1e4, "kilometres": 1e-3}


def _check_orientation(im: Image.Image, path: Path) -> None:
    try:
        orientation = im.getexif().get(_EXIF_ORIENTATION, 1)
    except Exception:  # a broken EXIF block is no orientation; the pixels decide
        return
    if orientation not in (1, None):
        what = _ORIENTATIONS.get(orientation, "an unknown orientation")
        raise InputError(
            f"EXIF orientation {orientation} ({what}): the stored pixels are not the upright image and "
            "the intrinsics could be for either; save the image upright without the tag (e.g. "
            "PIL.ImageOps.exif_transpose) and give K for it",
            path=path,
        )


def _open_loaded(path: Path) -> Image.Image:
    """Open and fully decode an image, closing the file even when decoding fails."""
    try:
        with Image.open(path) as im:
            im.load()
            _check_orientation(im, path)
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


def median_depth(depth_m: np.ndarray) -> float | None:
    """The median of the readings (finite, > 0) of a depth image, or None where there is none."""
    depth_m = np.asarray(depth_m)
    valid = depth_m[np.isfinite(depth_m) & (depth_m > 0)]
    return float(np.median(valid)) if valid.size else None


def unit_of(factor: float) -> str:
    """The unit a depth that is ``factor`` times its value in metres is in (``1000`` -> millimetres)."""
    return min(_UNITS, key=lambda u: abs(np.log10(factor) - np.log10(_UNITS[u])))


def depth_unit_problem(depth_m: np.ndarray) -> tuple[str, float] | None:
    """(the unit it looks like, the median) when the median reading of a depth image said to be in
    metres is outside ``PLAUSIBLE_DEPTH_M``, else None (also for an image without readings)."""
    m = median_depth(depth_m)
    if m is None:
        return None
    lo, hi = PLAUSIBLE_DEPTH_M
    if lo <= m <= hi:
        return None
    return unit_of(m), m  # relative to 1 m, the middle of the plausible range (log scale)


def check_depth_metres(depth_m: np.ndarray, *, path: Path | None = None, field: str = "depth") -> None:
    """Refuse a depth image (H, W) that is not metres: non-finite or negative values, or a median reading
    outside ``PLAUSIBLE_DEPTH_M`` ("depth looks like millimetres; depth must be metres")."""
    depth_m = np.asarray(depth_m)
    if not np.all(np.isfinite(depth_m)) or (depth_m.size and float(depth_m.min()) < 0):
        raise InputError("expected finite depths >= 0 in metres (0 = no reading)", path=path, field=field)
    problem = depth_unit_problem(depth_m)
    if problem is not None:
        unit, m = problem
        lo, hi = PLAUSIBLE_DEPTH_M
        raise InputError(
            f"depth looks like {unit} (median reading {m:.4g}, where {lo:g} to {hi:g} m is plausible); "
            "depth must be metres",
            path=path,
            field=field,
        )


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
            _check_orientation(im, path)
            return int(im.size[0]), int(im.size[1])
    except FileNotFoundError:
        raise InputError("image file not found", path=path) from None
    except (OSError, SyntaxError, ValueError) as e:
        raise InputError(f"cannot read the image header: {e}", path=path) from None
