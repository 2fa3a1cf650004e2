"""The object set of a synthetic dataset: demo objects, a BOP ``models/`` folder, or one user mesh."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

from eprogdr.bop.models import (
    MODELS_INFO,
    models_info_entry,
    ply_bytes,
    read_models,
    read_user_mesh,
    user_mesh_symmetries,
)
from eprogdr.bop.records import ObjectModel
from eprogdr.errors import InputError
from eprogdr.synth.config import SynthConfig
from eprogdr.synth.layout import CatalogEntry, catalog_entry, mug_feature_direction
from eprogdr.synth.objects import DEMO_OBJECT_NAMES, demo_objects

#: Demo objects whose handle-like part can hide behind the body (see ``layout.sample_layout``).
_HIDING_DEMO_NAMES = ("mug",)


def load_object_set(config: SynthConfig) -> list[ObjectModel]:
    """The models named by ``config`` (metres), sorted by obj_id.

    ``models_path`` may be a BOP models folder (with ``models_info.json``) or a mesh file (PLY, OBJ,
    GLB, ...; obj_id 1, units ``mesh_units``, symmetries from ``symmetries_path`` or a
    ``models_info.json`` beside it); otherwise the demo objects
    (``object_ids``, or all of them).
    """
    if config.models_path is not None:
        path = Path(config.models_path)
        if path.is_dir():
            if not (path / MODELS_INFO).is_file():
                raise InputError(f"a models folder needs {MODELS_INFO}", path=path, field="models")
            return [m for _, m in sorted(read_models(path).items())]
        if not path.exists():
            raise InputError("no such models folder or mesh file", path=path, field="models")
        disc, cont, _ = user_mesh_symmetries(path, 1, config.symmetries_path)
        return [read_user_mesh(path, 1, config.mesh_units, disc, cont)]
    models = demo_objects()
    if config.object_ids is None:
        return models
    by_id = {m.obj_id: m for m in models}
    unknown = [i for i in config.object_ids if i not in by_id]
    if unknown:
        raise InputError(
            f"unknown demo object id(s) {unknown}; expected ids among {sorted(DEMO_OBJECT_NAMES)} "
            f"({', '.join(f'{k}={v}' for k, v in sorted(DEMO_OBJECT_NAMES.items()))})",
            field="objects",
        )
    return [by_id[i] for i in sorted(config.object_ids)]


def build_catalog(models: Sequence[ObjectModel], demo: bool) -> list[CatalogEntry]:
    """Placement data of each model; with ``demo``, the mug gets its handle direction."""
    entries = []
    for m in models:
        feature = None
        if demo and DEMO_OBJECT_NAMES.get(m.obj_id) in _HIDING_DEMO_NAMES:
            feature = mug_feature_direction(m)
        entries.append(catalog_entry(m, feature))
    return entries


def models_digest(models: Sequence[ObjectModel]) -> str:
    """Hash of the models as they are written (PLY bytes and models_info entries)."""
    h = hashlib.sha256()
    for m in models:
        mesh_mm = m.mesh.copy()
        mesh_mm.apply_scale(1000.0)
        h.update(str(m.obj_id).encode())
        h.update(ply_bytes(mesh_mm))
        h.update(repr(sorted(models_info_entry(m).items())).encode())
    return h.hexdigest()[:16]
