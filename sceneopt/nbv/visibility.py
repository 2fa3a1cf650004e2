"""How much of each object a candidate camera would see: inside the image, not hidden by the others.

Rendered with the project's CPU ray caster (``eprogdr.render``) at a reduced resolution (``scale``
of the image side, 1/4 by default: the fraction changes little, the cost by the square).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh

from eprogdr.geometry import invert_pose
from eprogdr.render import RenderInstance, render_depth, render_scene


def scaled_camera(K: np.ndarray, width: int, height: int, scale: float) -> tuple[np.ndarray, int, int]:
    """(K (3, 3), width, height) of the image resampled by ``scale`` (pixel centres at integers)."""
    w, h = max(1, round(width * scale)), max(1, round(height * scale))
    sx, sy = w / width, h / height
    Ks = np.asarray(K, dtype=np.float64).copy()
    Ks[0] *= sx
    Ks[1] *= sy
    # Pixel centres at integer coordinates: u' + 0.5 = s (u + 0.5).
    Ks[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    Ks[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return Ks, w, h


def full_area(mesh: trimesh.Trimesh, T_cam_obj: np.ndarray, K: np.ndarray, width: int, height: int) -> int:
    """Pixels of the object's silhouette without the image border (on a canvas 3x the image: an
    object mostly outside the image counts its whole area, as BOP's ``px_count_all``)."""
    K_big = np.asarray(K, dtype=np.float64).copy()
    K_big[0, 2] += width
    K_big[1, 2] += height
    return int((render_depth(mesh, T_cam_obj, K_big, 3 * width, 3 * height) > 0).sum())


def visible_fractions(
    meshes: Sequence[trimesh.Trimesh],
    T_world_obj: Sequence[np.ndarray],
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    scale: float = 0.25,
) -> tuple[np.ndarray, np.ndarray]:
    """(fractions (n,), visible pixels (n,) at full resolution) of each object from this camera.

    fraction = visible pixels / the whole silhouette's pixels (0 for an object behind the camera or
    entirely outside the image); occluders are the other objects at their given poses."""
    Ks, w, h = scaled_camera(K, width, height, scale)
    T_cw = invert_pose(np.asarray(T_world_cam, dtype=np.float64))
    T_co = [T_cw @ np.asarray(T, dtype=np.float64) for T in T_world_obj]
    n = len(meshes)
    if n == 0:
        return np.zeros(0), np.zeros(0)
    out = render_scene(
        [RenderInstance(m, T, i) for i, (m, T) in enumerate(zip(meshes, T_co, strict=True))],
        Ks,
        w,
        h,
        amodal=False,
    )
    visible = np.bincount(out.instance_index[out.instance_index >= 0].ravel(), minlength=n).astype(np.float64)
    fractions = np.zeros(n)
    for i in np.flatnonzero(visible > 0):
        total = full_area(meshes[i], T_co[i], Ks, w, h)
        fractions[i] = min(1.0, visible[i] / max(total, 1))
    return fractions, visible / (scale * scale)
