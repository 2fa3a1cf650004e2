"""Configuration of the synthetic dataset generator: one frozen dataclass, loadable from YAML or JSON.

The fingerprint of a configuration (what a scene's content depends on) is written into every
scene folder, so that a resumed run can tell a finished scene of the same configuration (skip it)
from one made with different settings (refuse to mix them).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from eprogdr.errors import InputError
from eprogdr.text_files import load_mapping

SPLITS = ("train_pbr", "test")
_TUPLE_FIELDS = (
    "objects_per_scene",
    "distractors_per_scene",
    "noise_std",
    "blur_sigma",
    "light_intensity",
    "ambient",
)
# Bump when a change of the generator changes the files it writes for the same configuration.
GENERATOR_VERSION = 1


@dataclass(frozen=True)
class SynthConfig:
    """Everything that decides the content of a synthetic BOP dataset.

    split: ``"train_pbr"`` (a random camera per image, JPEG rgb) or ``"test"`` (multi-view: ``views``
    cameras around each static scene, PNG rgb, ``test_targets_bop19.json``).
    n_scenes: scene ids 0 .. n_scenes-1. images_per_scene (train_pbr) / views (test): images per scene.
    width, height, hfov_deg: the camera (square pixels, principal point at the centre).
    object_ids: demo objects to use (None = all); models_path: a BOP ``models/`` folder or a mesh file
    (PLY/OBJ/GLB, units ``mesh_units``, obj_id 1) used instead of the demo objects; its symmetries
    come from ``symmetries_path`` (a BOP ``models_info.json``-style file, mm) or from a
    ``models_info.json`` beside the mesh, else it has none.
    objects_per_scene, distractors_per_scene: inclusive count ranges.
    depth_scale: raw depth PNG value x depth_scale = mm. noise_std, blur_sigma: ranges of the image
    effects (8-bit units, pixels); light_intensity, ambient: ranges of the random lighting.
    workers: processes rendering scenes in parallel (does not change any file).
    """

    split: str = "test"
    n_scenes: int = 2
    images_per_scene: int = 10
    views: int = 6
    width: int = 640
    height: int = 480
    hfov_deg: float = 60.0
    seed: int = 0
    object_ids: tuple[int, ...] | None = None
    models_path: Path | None = None
    mesh_units: str = "m"
    symmetries_path: Path | None = None
    objects_per_scene: tuple[int, int] = (5, 10)
    distractors_per_scene: tuple[int, int] = (2, 5)
    depth_scale: float = 0.1
    noise_std: tuple[float, float] = (1.0, 4.0)
    blur_sigma: tuple[float, float] = (0.0, 0.8)
    light_intensity: tuple[float, float] = (0.6, 1.0)
    ambient: tuple[float, float] = (0.2, 0.45)
    workers: int = 1

    def __post_init__(self) -> None:
        # accept lists and strings from Python callers; store tuples and Paths (hashable, comparable)
        for name in (*_TUPLE_FIELDS, "object_ids"):
            v = getattr(self, name)
            if isinstance(v, list):
                object.__setattr__(self, name, tuple(v))
        for name in ("models_path", "symmetries_path"):
            if isinstance(getattr(self, name), str):
                object.__setattr__(self, name, Path(getattr(self, name)))
        if self.split not in SPLITS:
            raise InputError(f"expected one of {list(SPLITS)}, got {self.split!r}", field="split")
        for name in ("n_scenes", "images_per_scene", "views", "width", "height", "seed", "workers"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise InputError(f"expected an integer, got {v!r}", field=name)
        for name, lo in (("n_scenes", 0), ("images_per_scene", 1), ("views", 1), ("workers", 1), ("seed", 0)):
            if getattr(self, name) < lo:
                raise InputError(f"expected an integer >= {lo}, got {getattr(self, name)}", field=name)
        if not (8 <= self.width <= 8192 and 8 <= self.height <= 8192):
            raise InputError(
                f"image size must be within 8..8192 pixels, got {self.width}x{self.height}",
                field="width/height",
            )
        if not (math.isfinite(self.depth_scale) and self.depth_scale > 0):
            raise InputError(f"expected a positive number, got {self.depth_scale!r}", field="depth_scale")
        if self.object_ids is not None:
            if not self.object_ids or not all(isinstance(i, int) and i > 0 for i in self.object_ids):
                raise InputError(
                    f"expected a non-empty list of positive ids, got {self.object_ids!r}", field="object_ids"
                )
            if len(set(self.object_ids)) != len(self.object_ids):
                raise InputError(f"ids are repeated: {list(self.object_ids)}", field="object_ids")
        if self.object_ids is not None and self.models_path is not None:
            raise InputError(
                "give either object_ids (demo objects) or models_path, not both", field="object_ids"
            )
        if self.mesh_units not in ("m", "cm", "mm"):
            raise InputError(f"expected 'm', 'cm' or 'mm', got {self.mesh_units!r}", field="mesh_units")
        for name in ("objects_per_scene", "distractors_per_scene"):
            _check_range(getattr(self, name), name, integer=True)
        if self.objects_per_scene[1] < 1:
            raise InputError("at least one object per scene is needed", field="objects_per_scene")
        for name in ("noise_std", "blur_sigma", "light_intensity", "ambient"):
            _check_range(getattr(self, name), name, integer=False)

    @property
    def multiview(self) -> bool:
        return self.split == "test"

    @property
    def images_in_scene(self) -> int:
        return self.views if self.multiview else self.images_per_scene

    @property
    def rgb_suffix(self) -> str:
        # BOP: PBR training images are JPEG, every other split PNG.
        return ".jpg" if self.split == "train_pbr" else ".png"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict of the fields (paths as strings, tuples as lists)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Path):
                v = str(v)
            elif isinstance(v, tuple):
                v = list(v)
            out[f.name] = v
        return out

    def fingerprint(self, models_digest: str) -> str:
        """Hash of what a scene's files depend on: every field but n_scenes and workers, plus the models."""
        d = self.to_dict()
        # The models digest covers what models_path and symmetries_path point at.
        for k in ("n_scenes", "workers", "models_path", "symmetries_path"):
            d.pop(k)
        d["generator_version"] = GENERATOR_VERSION
        d["models"] = models_digest
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]

    def replace(self, **changes: Any) -> SynthConfig:
        return dataclasses.replace(self, **changes)


def _check_range(value: Any, name: str, integer: bool) -> None:
    kind = int if integer else (int, float)
    ok = (
        isinstance(value, tuple)
        and len(value) == 2
        and all(isinstance(x, kind) and not isinstance(x, bool) and math.isfinite(x) for x in value)
        and 0 <= value[0] <= value[1]
    )
    if not ok:
        what = "integers" if integer else "numbers"
        raise InputError(f"expected [lo, hi] {what} with 0 <= lo <= hi, got {value!r}", field=name)


def config_from_mapping(data: Any, path: Path | None = None) -> SynthConfig:
    """Build a SynthConfig from a mapping of field names (as in a YAML/JSON file); errors name the field."""
    if not isinstance(data, dict):
        raise InputError(f"expected a mapping of settings, got {type(data).__name__}", path=path)
    known = {f.name for f in fields(SynthConfig)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in known:
            raise InputError(f"unknown setting (expected one of {sorted(known)})", path=path, field=str(key))
        if key in _TUPLE_FIELDS:
            if not (isinstance(value, (list, tuple)) and len(value) == 2):
                raise InputError(f"expected a list [lo, hi], got {value!r}", path=path, field=key)
            value = tuple(value)
        elif key == "object_ids" and value is not None:
            if not isinstance(value, (list, tuple)):
                raise InputError(f"expected a list of ids, got {value!r}", path=path, field=key)
            value = tuple(value)
        elif key == "models_path" and value is not None:
            value = Path(value)
            if path is not None and not value.is_absolute():
                value = path.parent / value
        kwargs[key] = value
    try:
        return SynthConfig(**kwargs)
    except InputError as e:
        raise InputError(e.detail, path=path, field=e.field) from None
    except TypeError as e:
        raise InputError(f"bad value: {e}", path=path) from None


def load_config(path: str | Path) -> SynthConfig:
    """Read a SynthConfig from a ``.yaml``/``.yml`` or ``.json`` file."""
    path = Path(path)
    return config_from_mapping(load_mapping(path), path)
