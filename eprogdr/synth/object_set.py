"""The object set of a synthetic dataset: demo objects, a BOP ``models/`` folder, or one user mesh."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

from eprogdr.bop.models import models_info_entry, ply_bytes, read_model_source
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
        # The same reading as every command's --models (sceneopt run's too).
        source = read_model_source(
            config.models_path,
            mesh_units=config.mesh_units,
            symmetries=config.symmetries_path,
            suggest=False,
            field="models",
        )
        return [m for _, m in sorted(source.models.items())]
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
