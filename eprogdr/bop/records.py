"""Typed records of a BOP dataset, in metres (the BOP format: Hodaň et al., ECCV 2018; ``docs/bop.md``).

The reader (``eprogdr.bop.dataset``) converts millimetres to metres when it builds these;
nothing downstream sees millimetres. Records hold paths, not pixels: images are loaded on
demand by ``eprogdr.bop.dataset.load_rgb``/``load_depth``/``load_mask`` (a record) or
``eprogdr.bop.images.read_*`` (a path).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh


@dataclass(frozen=True, eq=False)
class Camera:
    """Intrinsics and, when known, the pose of one camera (one image).

    K: (3, 3) pixels. ``depth_scale``: raw depth PNG value x depth_scale = millimetres (BOP).
    ``T_world_cam``: (4, 4) metres, from BOP's ``cam_R_w2c``/``cam_t_w2c`` (inverted), or None.
    """

    K: np.ndarray
    depth_scale: float | None = None
    T_world_cam: np.ndarray | None = None


@dataclass(frozen=True)
class GTInfo:
    """One entry of ``scene_gt_info.json`` (pixels; bboxes are x, y, w, h, -1 when nothing visible)."""

    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float


@dataclass(frozen=True, eq=False)
class GTInstance:
    """One ground-truth object instance in one image. ``T_cam_obj``: (4, 4) metres."""

    gt_id: int
    obj_id: int
    T_cam_obj: np.ndarray
    info: GTInfo | None = None


@dataclass(frozen=True, eq=False)
class ImageRecord:
    """One image of a scene: its camera, ground truth and the paths of its files.

    ``mask_paths[gt_id]`` / ``mask_visib_paths[gt_id]``: amodal and visible masks, when present.
    """

    scene_id: int
    im_id: int
    camera: Camera
    gt: tuple[GTInstance, ...]
    rgb_path: Path | None
    depth_path: Path | None = None
    mask_paths: Mapping[int, Path] = field(default_factory=dict)
    mask_visib_paths: Mapping[int, Path] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """An object's mesh in metres, its size and its BOP symmetries (translations in metres).

    symmetries_discrete: (S, 4, 4) rigid transforms in the model frame, identity not listed.
    symmetries_continuous: ((axis (3,), offset (3,) metres), ...).
    """

    obj_id: int
    mesh: trimesh.Trimesh
    diameter: float
    bbox_min: np.ndarray
    bbox_size: np.ndarray
    symmetries_discrete: np.ndarray
    symmetries_continuous: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    path: Path | None = None

    @property
    def is_symmetric(self) -> bool:
        return len(self.symmetries_discrete) > 0 or len(self.symmetries_continuous) > 0

    @property
    def vertices(self) -> np.ndarray:
        """(N, 3) metres."""
        return np.asarray(self.mesh.vertices, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Scene:
    """One scene folder of a split: its images by ``im_id``."""

    split: str
    scene_id: int
    images: Mapping[int, ImageRecord]


@dataclass(frozen=True)
class TestTarget:
    """One entry of ``test_targets_bop19.json``."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int
