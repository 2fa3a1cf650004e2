"""What the network and its losses need to know about each object, computed once per model.

- ``bbox_min``/``bbox_size``: the normalisation of object coordinates, x̂ = (X − min) / size ∈ [0, 1]³
  (GDRNPP's X / extent + 0.5 for a model centred on its box; this form also holds for off-centre models).
- ``fps_points``: 64 farthest-point samples of the surface — the surface regions of GDR-Net's SRA.
  Neither trimesh nor torch offers farthest-point sampling, so it is written here (greedy, O(n·k)).
- ``model_points``: points for the point-matching loss; ``symmetries``: BOP symmetry transforms,
  identity first, continuous ones discretised (``eprogdr.bop.symmetry``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import trimesh

from eprogdr.bop.records import ObjectModel
from eprogdr.bop.symmetry import symmetry_transforms

NUM_REGIONS = 64


def farthest_point_sampling(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """(k, 3) greedy farthest-point subset of points (N, 3), starting at ``points[start]``."""
    if len(points) < k:
        raise ValueError(f"need at least {k} points, got {len(points)}")
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = start
    d = np.linalg.norm(points - points[start], axis=1)
    for i in range(1, k):
        chosen[i] = int(np.argmax(d))
        d = np.minimum(d, np.linalg.norm(points - points[chosen[i]], axis=1))
    return points[chosen]


@dataclass(frozen=True, eq=False)
class ObjectGeometry:
    """Per-object constants, metres. fps_points (64, 3); model_points (P, 3); symmetries (S, 4, 4)."""

    obj_id: int
    bbox_min: np.ndarray
    bbox_size: np.ndarray
    diameter: float
    fps_points: np.ndarray
    model_points: np.ndarray
    symmetries: np.ndarray


def object_geometry(
    model: ObjectModel, *, num_model_points: int = 1000, max_sym_disc_step: float = 0.01, seed: int = 0
) -> ObjectGeometry:
    """Geometry of one model; deterministic for a given seed (surface samples)."""
    rng = np.random.default_rng(seed)
    surface, _ = trimesh.sample.sample_surface(model.mesh, 8 * num_model_points, seed=rng)
    surface = np.asarray(surface, dtype=np.float64)
    fps = farthest_point_sampling(surface, NUM_REGIONS)
    pts = surface[rng.choice(len(surface), size=num_model_points, replace=False)]
    return ObjectGeometry(
        obj_id=model.obj_id,
        bbox_min=np.asarray(model.bbox_min, dtype=np.float64),
        bbox_size=np.asarray(model.bbox_size, dtype=np.float64),
        diameter=float(model.diameter),
        fps_points=fps,
        model_points=pts,
        symmetries=symmetry_transforms(model, max_sym_disc_step),
    )


def object_geometries(models: Mapping[int, ObjectModel], **kwargs) -> dict[int, ObjectGeometry]:
    """``object_geometry`` of every model, by obj_id (sorted)."""
    return {obj_id: object_geometry(models[obj_id], **kwargs) for obj_id in sorted(models)}
