"""Synthetic cameras: intrinsics from an image size and field of view, and camera poses around the table.

The world frame has the table top at ``z = 0`` with ``z`` up; cameras follow OpenCV (x right, y down,
z forward). ``train_pbr`` images get independent random cameras (distance, elevation, azimuth,
in-plane roll) looking at a random point of the table centre region; a multi-view ``test`` scene gets
V cameras spread over a ring / hemisphere band, all looking at the table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from eprogdr.errors import InputError
from eprogdr.geometry import look_at


@dataclass(frozen=True)
class CameraRanges:
    """Ranges of the camera sampling (metres, radians).

    ``distance``: camera centre to its look-at point; ``elevation``: angle above the table plane
    (kept below 90° so that the world ``z`` axis defines "up" in the image); ``roll``: in-plane
    rotation about the optical axis (train_pbr only; test cameras are upright like a hand-held or
    tripod camera); ``target_radius``: look-at points are drawn in a disc of this radius around the
    table centre, ``target_height`` above it.
    """

    distance: tuple[float, float] = (0.55, 0.9)
    elevation: tuple[float, float] = (math.radians(20.0), math.radians(70.0))
    roll: tuple[float, float] = (math.radians(-30.0), math.radians(30.0))
    target_radius: float = 0.06
    target_height: float = 0.04
    azimuth_jitter: float = math.radians(8.0)

    def __post_init__(self) -> None:
        for name in ("distance", "elevation", "roll"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise InputError(f"expected a range (lo, hi) with lo <= hi, got {(lo, hi)}", field=name)
        if self.distance[0] <= 0:
            raise InputError(f"camera distance must be positive, got {self.distance}", field="distance")
        if not (0.0 < self.elevation[0] and self.elevation[1] < math.radians(89.0)):
            raise InputError(
                f"elevation must lie in (0°, 89°), got {tuple(math.degrees(e) for e in self.elevation)}°",
                field="elevation",
            )


def intrinsics(width: int, height: int, hfov_deg: float = 60.0) -> np.ndarray:
    """Pinhole K (3, 3) with square pixels, the principal point at the image centre.

    Pixel centres are at integer coordinates (OpenCV), so the centre is ``((W - 1) / 2, (H - 1) / 2)``.
    """
    if width < 8 or height < 8:
        raise InputError(f"image size must be at least 8x8, got {width}x{height}", field="width/height")
    if not 10.0 <= hfov_deg <= 150.0:
        raise InputError(
            f"horizontal field of view must be in [10, 150] degrees, got {hfov_deg}", field="hfov"
        )
    f = 0.5 * width / math.tan(0.5 * math.radians(hfov_deg))
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _spherical(target: np.ndarray, distance: float, elevation: float, azimuth: float) -> np.ndarray:
    ce = math.cos(elevation)
    return target + distance * np.array([ce * math.cos(azimuth), ce * math.sin(azimuth), math.sin(elevation)])


def _target(rng: np.random.Generator, ranges: CameraRanges) -> np.ndarray:
    r = ranges.target_radius * math.sqrt(rng.uniform())
    a = rng.uniform(0.0, 2.0 * math.pi)
    return np.array([r * math.cos(a), r * math.sin(a), ranges.target_height])


def random_cameras(rng: np.random.Generator, n: int, ranges: CameraRanges) -> np.ndarray:
    """``n`` independent random cameras (train_pbr): T_world_cam (n, 4, 4)."""
    out = np.empty((n, 4, 4))
    for i in range(n):
        target = _target(rng, ranges)
        d = rng.uniform(*ranges.distance)
        # uniform in sin(elevation) = uniform over the area of the spherical band
        e = math.asin(rng.uniform(math.sin(ranges.elevation[0]), math.sin(ranges.elevation[1])))
        a = rng.uniform(0.0, 2.0 * math.pi)
        roll = rng.uniform(*ranges.roll)
        out[i] = look_at(_spherical(target, d, e, a), target, roll)
    return out


def ring_cameras(rng: np.random.Generator, n: int, ranges: CameraRanges) -> np.ndarray:
    """``n`` cameras of one static scene (multi-view test): T_world_cam (n, 4, 4).

    Azimuths are evenly spaced (random start, small jitter) so the views surround the table; the
    elevations are spread over the band (stratified), giving low views in which objects hide each
    other (and a mug hides its handle) next to high views that see them.
    """
    out = np.empty((n, 4, 4))
    start = rng.uniform(0.0, 2.0 * math.pi)
    sin_lo, sin_hi = math.sin(ranges.elevation[0]), math.sin(ranges.elevation[1])
    strata = rng.permutation(n)
    target = np.array([0.0, 0.0, ranges.target_height])
    for i in range(n):
        a = start + 2.0 * math.pi * i / n + rng.uniform(-ranges.azimuth_jitter, ranges.azimuth_jitter)
        u = (strata[i] + rng.uniform()) / n
        e = math.asin(sin_lo + u * (sin_hi - sin_lo))
        d = rng.uniform(*ranges.distance)
        out[i] = look_at(_spherical(target, d, e, a), target, 0.0)
    return out
