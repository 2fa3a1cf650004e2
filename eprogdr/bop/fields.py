"""Validation of the fields of BOP files: numbers, integers, ids, rotations, intrinsics, depth scales;
errors name file and field.

The geometric rules (what a rotation, a pose and intrinsics must satisfy) are those of
``eprogdr.geometry``'s validation section; this module applies them to values read from files.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from eprogdr.bop.json_io import MAX_JSON_INT, parse_int_key
from eprogdr.errors import InputError
from eprogdr.geometry import ROTATION_TOL, check_intrinsics, rotation_problem

__all__ = [
    "DEPTH_SCALE_RANGE",
    "ROTATION_TOL",
    "bop_id",
    "finite_floats",
    "normalize_image_record",
    "parse_depth_scale",
    "parse_intrinsics",
    "parse_rotation",
    "require_int",
    "require_number",
    "require_range",
]

DEPTH_SCALE_RANGE = (1e-3, 1e3)
"""A ``depth_scale`` (raw depth value x depth_scale = millimetres) outside this range is no depth
image's: 0.1 and 1 are the usual, 1000 a float image in metres. Beyond it the depth overflows or
every reading rounds to nothing."""


def _shown(value: Any) -> str:
    shown = repr(value)
    return shown if len(shown) <= 120 else shown[:117] + "..."


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def finite_floats(value: Any, n: int, *, path: Path, field: str, where: str) -> np.ndarray:
    """Validate that ``value`` is a list of ``n`` finite numbers; return it as float64 (n,).

    ``where`` locates the entry in the file (e.g. ``"im_id 3, gt 0"``) for the error message.
    """
    if isinstance(value, (list, tuple)) and len(value) == n and all(_is_number(x) for x in value):
        try:
            arr = np.asarray(value, dtype=np.float64)
        except OverflowError:  # an int beyond a double
            arr = np.full(n, np.inf)
        if np.all(np.isfinite(arr)):
            return arr
    raise InputError(f"{where}: expected {n} finite numbers, got {_shown(value)}", path=path, field=field)


def require_int(value: Any, *, path: Path, field: str, where: str) -> int:
    """Validate an integer field (JSON ints; floats with an integral value are accepted), |n| < 2^63."""
    if isinstance(value, float) and math.isfinite(value) and value == int(value):
        value = int(value)
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) <= MAX_JSON_INT:
        return value
    raise InputError(f"{where}: expected an integer, got {_shown(value)}", path=path, field=field)


def require_number(value: Any, *, path: Path, field: str, where: str) -> float:
    """Validate a finite number field."""
    if _is_number(value):
        try:
            v = float(value)
        except OverflowError:
            v = math.inf
        if math.isfinite(v):
            return v
    raise InputError(f"{where}: expected a finite number, got {_shown(value)}", path=path, field=field)


def require_range(
    value: Any, lo: float, hi: float, *, path: Path | None, field: str, where: str, unit: str = ""
) -> float:
    """Validate a finite number in ``[lo, hi]`` (the bounds name what is plausible)."""
    v = require_number(value, path=path, field=field, where=where)  # type: ignore[arg-type]
    if not lo <= v <= hi:
        raise InputError(
            f"{where}: expected a number in [{lo:g}, {hi:g}]{unit}, got {v:g}", path=path, field=field
        )
    return v


def bop_id(text: str) -> int | None:
    """A BOP id (scene folder name, ``scene_id/im_id`` part): non-negative ASCII digits, else None.

    ``str.isdigit`` accepts ``"²"`` and ``"①"``, which ``int`` refuses: never test ids with it.
    """
    value = parse_int_key(text)
    return value if value is not None and value >= 0 and not text.startswith("-") else None


def parse_rotation(
    value: Any, *, path: Path, field: str, where: str, tol: float = ROTATION_TOL
) -> np.ndarray:
    """Validate a row-major rotation of 9 finite numbers; return (3, 3) float64.

    Rejects matrices whose ``R^T R`` differs from the identity by more than ``tol`` or whose
    determinant is not positive (reflections): ``eprogdr.geometry.rotation_problem``.
    """
    R = finite_floats(value, 9, path=path, field=field, where=where).reshape(3, 3)
    problem = rotation_problem(R, tol)
    if problem is not None:
        raise InputError(f"{where}: {problem}", path=path, field=field)
    return R


def parse_intrinsics(value: Any, *, path: Path, field: str, where: str) -> np.ndarray:
    """Validate a row-major K of 9 finite numbers by ``eprogdr.geometry.check_intrinsics`` (without the
    image size, which the image-set loader and the estimator add); return (3, 3) float64."""
    K = finite_floats(value, 9, path=path, field=field, where=where).reshape(3, 3)
    return check_intrinsics(K, path=path, field=field, where=where)


def parse_depth_scale(value: Any, *, path: Path, field: str = "depth_scale", where: str) -> float:
    """Validate a ``depth_scale`` (raw x depth_scale = mm): a number in ``DEPTH_SCALE_RANGE``."""
    v = require_number(value, path=path, field=field, where=where)
    if v <= 0:
        raise InputError(f"{where}: expected a positive number, got {v:g}", path=path, field=field)
    lo, hi = DEPTH_SCALE_RANGE
    if not lo <= v <= hi:
        raise InputError(
            f"{where}: expected a number in [{lo:g}, {hi:g}] (raw depth x depth_scale = millimetres), "
            f"got {v:g}",
            path=path,
            field=field,
        )
    return v


def normalize_image_record(record: Any) -> None:
    """In a frozen record's ``__post_init__``: ids to int, ``score`` and ``time`` to finite floats."""
    for f in ("scene_id", "im_id", "obj_id"):
        v = getattr(record, f)
        try:
            i = int(v)
        except (TypeError, ValueError, OverflowError):
            raise InputError(f"expected an integer, got {_shown(v)}", field=f) from None
        if abs(i) > MAX_JSON_INT:
            raise InputError(f"expected an integer below 2^63, got {_shown(v)}", field=f)
        object.__setattr__(record, f, i)
    for f in ("score", "time"):
        v = getattr(record, f)
        try:
            x = float(v)
        except OverflowError:
            x = math.inf
        if not math.isfinite(x):
            raise InputError(f"expected a finite number, got {_shown(v)}", field=f)
        object.__setattr__(record, f, x)
