"""Candidate camera poses for the next view: a band of a sphere around the scene, or a user's file.

Camera axes are OpenCV's (x right, y down, z forward); poses are ``T_world_cam`` (4, 4) in metres.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eprogdr.errors import InputError
from eprogdr.geometry import check_intrinsics, check_pose, make_pose
from sceneopt.problem import View
from sceneopt.scene import SceneEstimate

GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))


@dataclass(frozen=True, eq=False)
class Candidate:
    """One camera a picture could be taken from: T_world_cam (4, 4), K (3, 3), image width x height."""

    T_world_cam: np.ndarray
    K: np.ndarray
    width: int
    height: int

    @property
    def position(self) -> np.ndarray:
        """(3,) the camera centre in the world."""
        return np.asarray(self.T_world_cam[:3, 3], dtype=np.float64)

    @property
    def direction(self) -> np.ndarray:
        """(3,) the viewing direction (camera +z) in the world."""
        return np.asarray(self.T_world_cam[:3, 2], dtype=np.float64)


def camera_poses(estimate: SceneEstimate, views: Sequence[View]) -> dict[int, np.ndarray]:
    """view_id -> T_world_cam (4, 4): the solved cameras, else the views' priors."""
    poses = {c.view_id: np.asarray(c.T_world_cam, dtype=np.float64) for c in estimate.cameras}
    for v in views:
        if v.view_id not in poses and v.T_world_cam_prior is not None:
            poses[v.view_id] = np.asarray(v.T_world_cam_prior, dtype=np.float64)
    return poses


def scene_centre(estimate: SceneEstimate) -> np.ndarray:
    """(3,) the centroid of the fused objects' positions (metres)."""
    if not estimate.objects:
        raise InputError("the scene has no objects to look at", field="objects")
    return np.mean([np.asarray(o.T_world_obj)[:3, 3] for o in estimate.objects], axis=0)


def look_at_up(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """T_world_cam (4, 4) of an OpenCV camera at ``eye`` looking at ``target`` with image up ≈ ``up``.

    A view along ``up`` (undefined roll) takes any perpendicular image x axis."""
    z = np.asarray(target, dtype=np.float64) - np.asarray(eye, dtype=np.float64)
    z /= np.linalg.norm(z)
    y = -up + np.dot(up, z) * z  # image y points down: minus up, made orthogonal to the ray
    if np.linalg.norm(y) < 1e-9:
        helper = np.eye(3)[int(np.argmin(np.abs(z)))]
        y = helper - np.dot(helper, z) * z
    y /= np.linalg.norm(y)
    return make_pose(np.stack([np.cross(y, z), y, z], axis=1), eye)


def scene_frame(
    estimate: SceneEstimate, views: Sequence[View]
) -> tuple[np.ndarray, np.ndarray, float, float, float]:
    """(centre (3,), up (3,), distance, min elevation, max elevation) of the existing cameras.

    up: minus the cameras' mean image-y axis (people and robots hold cameras roughly level);
    distance: the median camera-centre distance; elevations (rad) of the cameras seen from the
    centre, measured against up."""
    poses = camera_poses(estimate, views)
    if not poses:
        raise InputError("the scene has no camera pose to place candidates around", field="cameras")
    centre = scene_centre(estimate)
    Ts = np.stack(list(poses.values()))
    up = -Ts[:, :3, 1].mean(axis=0)
    if np.linalg.norm(up) < 1e-6:  # cameras with opposite rolls: fall back to world +z
        up = np.array([0.0, 0.0, 1.0])
    up /= np.linalg.norm(up)
    offsets = Ts[:, :3, 3] - centre
    dist = np.linalg.norm(offsets, axis=1)
    elev = np.arcsin(np.clip((offsets @ up) / np.maximum(dist, 1e-12), -1.0, 1.0))
    return centre, up, float(np.median(dist)), float(elev.min()), float(elev.max())


def default_candidates(estimate: SceneEstimate, views: Sequence[View], n: int = 64) -> list[Candidate]:
    """``n`` cameras on the band of the sphere around the scene's centre at the existing cameras'
    median distance, between their lowest and highest elevation, looking at the centre, each with
    the intrinsics and image size of the first view.

    The points are a Fibonacci lattice of the band (equal area each: sin(elevation) uniform, the
    azimuth stepped by the golden angle), so no direction is favoured."""
    if n < 1:
        raise InputError(f"expected at least one candidate, got {n}", field="n")
    if not views:
        raise InputError("the scene has no views to take intrinsics from", field="views")
    centre, up, dist, e_lo, e_hi = scene_frame(estimate, views)
    # An orthonormal basis (a, b, up) of the world for the azimuth.
    a = np.cross(up, np.eye(3)[int(np.argmin(np.abs(up)))])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    s = np.sin(e_lo) + (np.arange(n) + 0.5) / n * (np.sin(e_hi) - np.sin(e_lo))
    az = np.arange(n) * GOLDEN_ANGLE
    c = np.sqrt(1.0 - s**2)
    dirs = c[:, None] * (np.cos(az)[:, None] * a + np.sin(az)[:, None] * b) + s[:, None] * up
    v0 = views[0]
    K = np.asarray(v0.K, dtype=np.float64)
    return [
        Candidate(look_at_up(centre + dist * d, centre, up), K, int(v0.width), int(v0.height)) for d in dirs
    ]


def read_candidates(path: str | Path, default: View | Candidate | None = None) -> list[Candidate]:
    """Candidates from a JSON file: a list (or ``{"candidates": [...]}``) whose entries are either a
    4x4 ``T_world_cam`` (metres) or ``{"T_world_cam": 4x4, "K": 3x3, "width": W, "height": H}``;
    K/width/height default to ``default``'s. Errors (InputError) name the file and the field."""
    path = Path(path)
    try:
        doc: Any = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("file not found", path=path) from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read the file ({err})", path=path) from None
    except json.JSONDecodeError as err:
        raise InputError(f"not valid JSON ({err.msg} at line {err.lineno})", path=path) from None
    entries = doc.get("candidates") if isinstance(doc, dict) else doc
    if not isinstance(entries, list) or not entries:
        raise InputError(
            "expected a non-empty list of candidates (4x4 T_world_cam or objects with T_world_cam)",
            path=path,
            field="candidates",
        )
    out = []
    for i, entry in enumerate(entries):
        where = f"candidates[{i}]"
        if isinstance(entry, dict):
            unknown = sorted(set(entry) - {"T_world_cam", "K", "width", "height"})
            if unknown:
                raise InputError(f"unknown keys {unknown}", path=path, field=where)
            if "T_world_cam" not in entry:
                raise InputError("missing", path=path, field=f"{where}.T_world_cam")
            T_raw, K_raw = entry["T_world_cam"], entry.get("K")
            w_raw, h_raw = entry.get("width"), entry.get("height")
        else:
            T_raw, K_raw, w_raw, h_raw = entry, None, None, None
        T = check_pose(T_raw, path=path, field=f"{where}.T_world_cam")
        size = []
        for name, raw in (("width", w_raw), ("height", h_raw)):
            if raw is None:
                if default is None:
                    raise InputError("missing (no view to take it from)", path=path, field=f"{where}.{name}")
                raw = getattr(default, name)
            if isinstance(raw, bool) or not isinstance(raw, int) or raw < 1:
                raise InputError(
                    f"expected a positive integer, got {raw!r}", path=path, field=f"{where}.{name}"
                )
            size.append(int(raw))
        if K_raw is None:
            if default is None:
                raise InputError("missing (no view to take it from)", path=path, field=f"{where}.K")
            K_raw = default.K
        K = check_intrinsics(K_raw, (size[0], size[1]), path=path, field=f"{where}.K")
        out.append(Candidate(T, K, size[0], size[1]))
    return out
