"""BOP19 results CSV (``scene_id,im_id,obj_id,score,R,t,time``): pose estimates in metres.

``t`` is millimetres in the file and metres in :class:`PoseEstimate`. Floats are written with
the shortest round-trip repr, so reading a written file gives the same poses up to one
rounding of the mm conversion. Per-image times must agree (the toolkit's
``check_consistent_timings``, 1 ms); rows of an image with an unknown time (-1) get the
image's known time.
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eprogdr.atomic_io import atomic_write_text
from eprogdr.bop.fields import normalize_image_record
from eprogdr.errors import InputError
from eprogdr.geometry import MAX_TRANSLATION_M, ROTATION_TOL, rotation_error
from eprogdr.text_files import read_text

HEADER = "scene_id,im_id,obj_id,score,R,t,time"
TIME_TOL = 1e-3  # seconds, as check_consistent_timings


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """One estimated object pose. ``T_cam_obj``: (4, 4) metres; ``time``: seconds per image, -1 unknown."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    T_cam_obj: np.ndarray
    time: float = -1.0

    def __post_init__(self) -> None:
        T = np.array(self.T_cam_obj, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(f"expected a finite (4, 4) pose, got shape {T.shape}", field="T_cam_obj")
        T.setflags(write=False)
        object.__setattr__(self, "T_cam_obj", T)
        normalize_image_record(self)

    @property
    def R(self) -> np.ndarray:
        return self.T_cam_obj[:3, :3]

    @property
    def t(self) -> np.ndarray:
        """(3,) metres."""
        return self.T_cam_obj[:3, 3]


def _image_times(estimates: Sequence[PoseEstimate], path: Path) -> dict[tuple[int, int], float]:
    known: dict[tuple[int, int], list[float]] = {}
    for e in estimates:
        known.setdefault((e.scene_id, e.im_id), [])
        if e.time >= 0:
            known[(e.scene_id, e.im_id)].append(e.time)
    out = {}
    for key, ts in known.items():
        if ts and max(ts) - min(ts) > TIME_TOL:
            raise InputError(
                f"scene_id {key[0]} im_id {key[1]}: times {min(ts):g} .. {max(ts):g} s differ by more than "
                f"{TIME_TOL:g} s (time is per image and must be the same on every row of the image)",
                path=path,
                field="time",
            )
        out[key] = max(ts) if ts else -1.0
    return out


def _fmt(x: float) -> str:
    x = float(x)
    return repr(0.0 if x == 0.0 else x)


def write_results_csv(path: str | Path, estimates: Iterable[PoseEstimate]) -> None:
    """Write a BOP19 results CSV with header, rows in the given order, atomically."""
    path = Path(path)
    estimates = list(estimates)
    times = _image_times(estimates, path)
    buf = io.StringIO()
    buf.write(HEADER + "\n")
    for i, e in enumerate(estimates):
        err = float(rotation_error(e.R))
        if not err <= ROTATION_TOL:
            raise InputError(
                f"estimate {i}: rotation is not orthonormal (error {err:.2e})", path=path, field="R"
            )
        R = " ".join(_fmt(v) for v in e.R.reshape(9))
        t = " ".join(_fmt(v * 1000.0) for v in e.t)
        tm = times[(e.scene_id, e.im_id)]
        buf.write(f"{e.scene_id},{e.im_id},{e.obj_id},{_fmt(e.score)},{R},{t},{_fmt(tm)}\n")
    atomic_write_text(path, buf.getvalue())


def _floats(s: str, n: int, path: Path, line: int, field: str) -> np.ndarray:
    parts = s.split()
    try:
        vals = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise InputError(
            f"line {line}: expected {n} space-separated numbers, got {s!r}", path=path, field=field
        ) from None
    if len(vals) != n or not np.all(np.isfinite(vals)):
        raise InputError(
            f"line {line}: expected {n} finite space-separated numbers, got {s!r}", path=path, field=field
        )
    return vals


def _int(s: str, path: Path, line: int, field: str) -> int:
    try:
        return int(s.strip())
    except ValueError:
        raise InputError(f"line {line}: expected an integer, got {s!r}", path=path, field=field) from None


def _float(s: str, path: Path, line: int, field: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise InputError(f"line {line}: expected a number, got {s!r}", path=path, field=field) from None
    if not math.isfinite(v):
        raise InputError(f"line {line}: expected a finite number, got {s!r}", path=path, field=field)
    return v


def read_results_csv(path: str | Path, check_timings: bool = True) -> list[PoseEstimate]:
    """Read a BOP19 results CSV (header optional, blank lines ignored), validating every field.

    With ``check_timings``, rows of one image whose known times differ by more than 1 ms raise.
    """
    path = Path(path)
    text = read_text(path)
    out = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        if line_no == 1 and HEADER in line:
            continue
        if not line.strip():
            continue
        elems = line.split(",")
        if len(elems) != 7:
            raise InputError(
                f"line {line_no}: expected 7 comma-separated fields ({HEADER}), got {len(elems)}",
                path=path,
            )
        scene_id = _int(elems[0], path, line_no, "scene_id")
        im_id = _int(elems[1], path, line_no, "im_id")
        obj_id = _int(elems[2], path, line_no, "obj_id")
        score = _float(elems[3], path, line_no, "score")
        R = _floats(elems[4], 9, path, line_no, "R").reshape(3, 3)
        err = float(rotation_error(R))
        if not err <= ROTATION_TOL:  # methods write R with ~6 decimals
            raise InputError(
                f"line {line_no}: R is not a rotation matrix (error {err:.2e})", path=path, field="R"
            )
        t = _floats(elems[5], 3, path, line_no, "t") / 1000.0
        if np.max(np.abs(t)) > MAX_TRANSLATION_M:
            raise InputError(
                f"line {line_no}: translation {elems[5].strip()!r} mm is beyond "
                f"{MAX_TRANSLATION_M * 1000:g} mm (expected millimetres)",
                path=path,
                field="t",
            )
        tm = _float(elems[6], path, line_no, "time")
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = t
        out.append(PoseEstimate(scene_id, im_id, obj_id, score, T, tm))
    if check_timings:
        _image_times(out, path)
    return out
