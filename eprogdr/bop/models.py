"""Object models: BOP ``models*/`` folders (PLY in mm + ``models_info.json``) and user meshes.

Reading goes through trimesh (it keeps vertex colours, normals and PLY textures) and scales
millimetres to metres. Writing uses a small PLY writer of its own because trimesh's exporter
writes RGBA colours and ``s/t`` texture coordinates without the ``comment TextureFile`` line,
while BOP models carry ``red/green/blue``, ``texture_u/texture_v`` and the texture file name,
as the toolkit's ``inout.save_ply`` writes them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from PIL import Image

from eprogdr.atomic_io import atomic_write_bytes
from eprogdr.bop.fields import bop_id, finite_floats, require_number
from eprogdr.bop.json_io import read_json, write_bop_json
from eprogdr.bop.records import ObjectModel
from eprogdr.bop.symmetry_search import SymmetrySuggestion, check_symmetries, suggest_symmetries
from eprogdr.errors import InputError
from eprogdr.geometry import rotation_error

MODELS_INFO = "models_info.json"
_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
_SYM_TOL = 1e-4


def model_filename(obj_id: int) -> str:
    return f"obj_{obj_id:06d}.ply"


def compute_diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (N, 3), exact.

    The farthest pair lies on the convex hull, so only hull vertices are compared; this keeps
    the exact definition of ``calc_model_info.py`` at a fraction of its O(N^2) cost.
    """
    pts = np.unique(np.asarray(vertices, dtype=np.float64), axis=0)
    if len(pts) < 2:
        return 0.0
    if len(pts) > 64:
        from scipy.spatial import ConvexHull, QhullError

        # The farthest pair lies on the hull; flat point sets have no 3D hull and keep every point.
        with contextlib.suppress(QhullError):
            pts = pts[ConvexHull(pts).vertices]
    best = 0.0
    for start in range(0, len(pts), 2048):
        chunk = pts[start : start + 2048]
        d2 = ((chunk[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d2.max()))
    return float(np.sqrt(best))


# ---------------------------------------------------------------------------------------------
# models_info.json


def _parse_symmetries(
    entry: Mapping[str, Any], obj_id: int, path: Path
) -> tuple[np.ndarray, tuple[tuple[np.ndarray, np.ndarray], ...]]:
    where = f"obj_id {obj_id}"
    disc = []
    raw_disc = entry.get("symmetries_discrete", [])
    if not isinstance(raw_disc, list):
        raise InputError(
            f"{where}: expected a list of 16-float lists", path=path, field="symmetries_discrete"
        )
    for i, s in enumerate(raw_disc):
        T = finite_floats(s, 16, path=path, field="symmetries_discrete", where=f"{where}, entry {i}").reshape(
            4, 4
        )
        err = float(rotation_error(T[:3, :3]))
        if not (err <= _SYM_TOL and np.allclose(T[3], [0.0, 0.0, 0.0, 1.0])):
            raise InputError(
                f"{where}, entry {i}: not a rigid transform (rotation error {err:.2e}, "
                f"last row {T[3].tolist()}; expected orthonormal R with det +1 and last row 0 0 0 1)",
                path=path,
                field="symmetries_discrete",
            )
        T[:3, 3] /= 1000.0
        disc.append(T)
    cont = []
    raw_cont = entry.get("symmetries_continuous", [])
    if not isinstance(raw_cont, list):
        raise InputError(
            f"{where}: expected a list of {{axis, offset}}", path=path, field="symmetries_continuous"
        )
    for i, s in enumerate(raw_cont):
        w = f"{where}, entry {i}"
        if not isinstance(s, Mapping) or "axis" not in s or "offset" not in s:
            raise InputError(
                f"{w}: expected {{'axis': [3], 'offset': [3]}}", path=path, field="symmetries_continuous"
            )
        axis = finite_floats(s["axis"], 3, path=path, field="symmetries_continuous.axis", where=w)
        norm = float(np.linalg.norm(axis))
        if norm < 1e-9:
            raise InputError(f"{w}: the axis is zero", path=path, field="symmetries_continuous.axis")
        offset = finite_floats(s["offset"], 3, path=path, field="symmetries_continuous.offset", where=w)
        cont.append((axis / norm, offset / 1000.0))
    disc_arr = np.stack(disc) if disc else np.zeros((0, 4, 4))
    return disc_arr, tuple(cont)


def read_models_info(path: str | Path) -> dict[int, dict[str, Any]]:
    """Read ``models_info.json`` (raw, millimetres) as {obj_id: entry}; checks it is an object of objects."""
    path = Path(path)
    info = read_json(path)
    if not isinstance(info, dict) or not all(isinstance(k, int) for k in info):
        raise InputError("expected an object mapping integer obj_ids to model entries", path=path)
    for obj_id, entry in info.items():
        if not isinstance(entry, dict):
            raise InputError(f"obj_id {obj_id}: expected an object, got {entry!r}", path=path)
    return info


def _load_mesh(path: Path) -> trimesh.Trimesh:
    if not path.is_file():
        raise InputError("model file not found", path=path)
    try:
        # Open the file ourselves so that it is closed; the resolver finds PLY/OBJ textures next to it.
        with open(path, "rb") as f:
            mesh = trimesh.load(
                f,
                file_type=path.suffix.lstrip(".").lower(),
                force="mesh",
                process=False,
                resolver=trimesh.resolvers.FilePathResolver(path),
            )
    except Exception as e:  # noqa: BLE001 - trimesh raises many types on bad files
        # trimesh's messages can be bare (a truncated binary PLY gives KeyError('list')): say what it means.
        raise InputError(
            f"cannot load the mesh (corrupt or unsupported file; trimesh: {type(e).__name__}: {e})", path=path
        ) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0:
        raise InputError("the file holds no triangle mesh with vertices", path=path)
    verts = np.asarray(mesh.vertices)
    bad_v = ~np.all(np.isfinite(verts), axis=1)
    if np.any(bad_v):
        i = int(np.flatnonzero(bad_v)[0])
        raise InputError(
            f"vertex {i} is {verts[i].tolist()}; expected finite coordinates "
            f"({int(bad_v.sum())} non-finite vertices)",
            path=path,
            field="vertex",
        )
    faces = np.asarray(mesh.faces)
    if faces.size:
        bad_f = np.any((faces < 0) | (faces >= len(verts)), axis=1)
        if np.any(bad_f):
            i = int(np.flatnonzero(bad_f)[0])
            raise InputError(
                f"face {i} is {faces[i].tolist()}; expected vertex indices in 0..{len(verts) - 1}",
                path=path,
                field="face",
            )
    return mesh


def read_models(models_dir: str | Path, obj_ids: Sequence[int] | None = None) -> dict[int, ObjectModel]:
    """Read a BOP models folder into {obj_id: ObjectModel} in metres (all ids, or ``obj_ids``)."""
    models_dir = Path(models_dir)
    info_path = models_dir / MODELS_INFO
    info = read_models_info(info_path)
    ids = sorted(info) if obj_ids is None else list(obj_ids)
    out: dict[int, ObjectModel] = {}
    for obj_id in ids:
        if obj_id not in info:
            raise InputError(f"obj_id {obj_id} is not listed", path=info_path)
        entry = info[obj_id]
        where = f"obj_id {obj_id}"
        if "diameter" not in entry:
            raise InputError(f"{where}: missing (the model diameter in mm)", path=info_path, field="diameter")
        diameter = require_number(entry["diameter"], path=info_path, field="diameter", where=where) / 1000.0
        if diameter <= 0:
            raise InputError(f"{where}: expected a positive diameter", path=info_path, field="diameter")
        mesh_path = models_dir / model_filename(obj_id)
        mesh = _load_mesh(mesh_path)
        mesh.apply_scale(0.001)
        bbox_min, bbox_size = [], []
        verts = np.asarray(mesh.vertices)
        for ax_i, ax in enumerate("xyz"):
            # models_info files made by calc_model_info.py always have these; compute them when absent.
            lo = entry.get(f"min_{ax}")
            size = entry.get(f"size_{ax}")
            lo_m = (
                require_number(lo, path=info_path, field=f"min_{ax}", where=where) / 1000.0
                if lo is not None
                else float(verts[:, ax_i].min())
            )
            size_m = (
                require_number(size, path=info_path, field=f"size_{ax}", where=where) / 1000.0
                if size is not None
                else float(np.ptp(verts[:, ax_i]))
            )
            bbox_min.append(lo_m)
            bbox_size.append(size_m)
        disc, cont = _parse_symmetries(entry, obj_id, info_path)
        model = ObjectModel(
            obj_id=obj_id,
            mesh=mesh,
            diameter=diameter,
            bbox_min=np.asarray(bbox_min),
            bbox_size=np.asarray(bbox_size),
            symmetries_discrete=disc,
            symmetries_continuous=cont,
            path=mesh_path,
        )
        # A declared symmetry that does not map the mesh onto itself would teach and score wrong poses.
        check_symmetries(model, path=info_path)
        out[obj_id] = model
    return out


#: Largest bounding-box side, in file units, above which a user mesh is read as millimetres: an
#: object more than 3 m across is implausible for 6D pose estimation, one under 3 mm too.
MM_GUESS_EXTENT = 3.0


def guess_mesh_units(path: str | Path) -> tuple[str, str]:
    """("m" or "mm", a one-line reason) for a mesh file whose units were not given, from its size.

    BOP models and most CAD exports are in millimetres; a mesh read in the wrong unit is 1000x too
    big or small, which shows up only later (as depths out of range), so the guess is stated.
    """
    path = Path(path)
    extent = float(np.max(np.ptp(np.asarray(_load_mesh(path).vertices, dtype=np.float64), axis=0)))
    if extent > MM_GUESS_EXTENT:
        return "mm", (
            f"{path.name} is {extent:.4g} units across: read as millimetres ({extent / 1000:.3g} m); "
            "pass --mesh-units m if it is in metres"
        )
    return "m", (
        f"{path.name} is {extent:.4g} units across: read as metres; "
        "pass --mesh-units mm if it is in millimetres"
    )


def user_mesh_symmetries(
    mesh_path: str | Path, obj_id: int, symmetries_path: str | Path | None = None
) -> tuple[np.ndarray, tuple[tuple[np.ndarray, np.ndarray], ...], Path | None]:
    """The symmetries of a user mesh from a BOP ``models_info.json``-style file (millimetres).

    The file is ``symmetries_path`` if given, else a ``models_info.json`` beside the mesh, else
    there are none. Its entry is the one of ``obj_id`` parsed from the mesh name (``obj_000005.ply``
    -> 5) when listed, else its only entry. Returns (discrete (S, 4, 4) in metres, continuous
    (axis, offset m), the file used or None).
    """
    mesh_path = Path(mesh_path)
    path = Path(symmetries_path) if symmetries_path is not None else mesh_path.parent / MODELS_INFO
    if symmetries_path is None and not path.is_file():
        return np.zeros((0, 4, 4)), (), None
    if not path.is_file():
        raise InputError("symmetries file not found", path=path, field="--symmetries")
    info = read_models_info(path)
    stem = mesh_path.stem
    named = int(stem[4:]) if stem.startswith("obj_") and bop_id(stem[4:]) is not None else None
    if named is not None and named in info:
        key = named
    elif len(info) == 1:
        key = next(iter(info))
    else:
        raise InputError(
            f"cannot tell which entry describes {mesh_path.name}: it lists obj_ids {sorted(info)}; name the "
            "mesh obj_XXXXXX.ply or give a file with one entry",
            path=path,
        )
    disc, cont = _parse_symmetries(info[key], key, path)
    return disc, cont, path


def read_user_mesh(
    path: str | Path,
    obj_id: int,
    units: str | None = "m",
    symmetries_discrete: np.ndarray | Sequence[np.ndarray] = (),
    symmetries_continuous: Sequence[tuple[np.ndarray, np.ndarray]] = (),
    *,
    symmetries_from: str | Path | None = None,
) -> ObjectModel:
    """Load any mesh trimesh reads (PLY, OBJ, GLB, ...) as an ObjectModel in metres.

    ``units`` is the unit of the file: "m" (default), "cm" or "mm", or None to guess it from the
    size (``guess_mesh_units``). Diameter and bounding box
    are computed from the vertices. Symmetries are given by the caller in metres in the model
    frame: discrete ones (S, 4, 4) without the identity, continuous ones as (axis, offset); one that
    does not map the mesh onto itself is refused (``symmetry_search.check_symmetries``; the error
    names ``symmetries_from``, the file they came from, or else the mesh).
    """
    path = Path(path)
    if units is None:
        units, _ = guess_mesh_units(path)
    if units not in _UNITS:
        raise InputError(f"expected units 'm', 'cm' or 'mm', got {units!r}", field="units")
    mesh = _load_mesh(path)
    if _UNITS[units] != 1.0:
        mesh.apply_scale(_UNITS[units])
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    disc = np.asarray(symmetries_discrete, dtype=np.float64).reshape(-1, 4, 4)
    for i, T in enumerate(disc):
        if not (rotation_error(T[:3, :3]) <= _SYM_TOL and np.allclose(T[3], [0, 0, 0, 1])):
            raise InputError(f"entry {i} is not a rigid 4x4 transform", field="symmetries_discrete")
    cont = []
    for i, (axis, offset) in enumerate(symmetries_continuous):
        axis = np.asarray(axis, dtype=np.float64).reshape(3)
        offset = np.asarray(offset, dtype=np.float64).reshape(3)
        norm = float(np.linalg.norm(axis))
        if not (np.isfinite(norm) and norm > 1e-9 and np.all(np.isfinite(offset))):
            raise InputError(
                f"entry {i}: expected a non-zero finite axis and finite offset", field="symmetries_continuous"
            )
        cont.append((axis / norm, offset))
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    model = ObjectModel(
        obj_id=int(obj_id),
        mesh=mesh,
        diameter=compute_diameter(verts),
        bbox_min=lo,
        bbox_size=hi - lo,
        symmetries_discrete=disc,
        symmetries_continuous=tuple(cont),
        path=path,
    )
    check_symmetries(model, path=symmetries_from if symmetries_from is not None else path)
    return model


# ---------------------------------------------------------------------------------------------
# one way to name the models of a command


@dataclass(frozen=True)
class ModelSource:
    """The models a ``--models PATH`` names (:func:`read_model_source`).

    models: {obj_id: ObjectModel} in metres. folder: the BOP models folder (None for a mesh file).
    mesh: the mesh file (None for a folder). units: the mesh file's units as used ("m", "cm", "mm";
    None for a folder). symmetries_file: the file the mesh's symmetries came from, or None.
    suggested: the symmetries found on a mesh given without any (``suggest``), else None.
    notes: one line each for the user: the units guessed, the symmetries' file, the suggestion.
    """

    models: dict[int, ObjectModel]
    folder: Path | None = None
    mesh: Path | None = None
    units: str | None = None
    symmetries_file: Path | None = None
    suggested: SymmetrySuggestion | None = None
    notes: tuple[str, ...] = ()


def read_model_source(
    path: str | Path,
    *,
    mesh_units: str | None = None,
    symmetries: str | Path | None = None,
    obj_id: int = 1,
    suggest: bool = True,
    field: str = "--models",
) -> ModelSource:
    """The models of a command's ``--models``: a BOP models folder or one mesh file, read the same way
    by every command (``eprogdr synth``, ``sceneopt run``).

    - A folder must hold ``models_info.json`` (read with :func:`read_models`); ``mesh_units`` and
      ``symmetries`` do not apply to it (it is in mm and declares its symmetries).
    - A mesh file (PLY, OBJ, GLB, ... anything trimesh reads) becomes obj_id ``obj_id`` in units
      ``mesh_units`` (None: guessed from its size, and said in ``notes``), with the symmetries of
      ``symmetries`` (a models_info.json-style file) or of a ``models_info.json`` beside it
      (:func:`user_mesh_symmetries`). Given none, with ``suggest`` the symmetries of its shape are
      found (``symmetry_search.suggest_symmetries``) and listed in ``notes`` with the JSON to declare
      them; they are not used unless declared (texture may break them).

    Declared symmetries that do not map their mesh onto itself are refused (InputError).
    """
    path = Path(path)
    if path.is_dir():  # in mm, with its own symmetries: mesh_units and symmetries do not apply
        if not (path / MODELS_INFO).is_file():
            raise InputError(
                f"a models folder needs {MODELS_INFO} (give a BOP models folder or one mesh file)",
                path=path,
                field=field,
            )
        return ModelSource(models=read_models(path), folder=path)
    if not path.exists():
        raise InputError(
            "no such models folder or mesh file (give a BOP models folder or a PLY/OBJ/GLB mesh)",
            path=path,
            field=field,
        )
    notes: list[str] = []
    units = mesh_units
    if units is None:
        units, why = guess_mesh_units(path)
        notes.append(f"mesh units: {why}")
    disc, cont, used = user_mesh_symmetries(path, obj_id, symmetries)
    if used is not None:
        notes.append(f"symmetries: from {used}")
    model = read_user_mesh(path, obj_id, units, disc, cont, symmetries_from=used)
    suggested = None
    if used is None and suggest and len(model.mesh.faces):
        suggested = suggest_symmetries(model)
        if suggested.found:
            entry = {str(obj_id): suggested.models_info_fields()}
            notes.append(
                f"symmetries: none declared for {path.name}; its shape maps onto itself under "
                f"{', '.join(suggested.describe())}. If its texture does too, declare them in a "
                f"{MODELS_INFO} beside it (or a --symmetries file): {json.dumps(entry)}"
            )
    return ModelSource(
        models={model.obj_id: model},
        mesh=path,
        units=units,
        symmetries_file=used,
        suggested=suggested,
        notes=tuple(notes),
    )


# ---------------------------------------------------------------------------------------------
# writing


def _vertex_colors(mesh: trimesh.Trimesh) -> np.ndarray | None:
    vis = mesh.visual
    if getattr(vis, "kind", None) == "vertex":
        cols = np.asarray(vis.vertex_colors)
        if len(cols) == len(mesh.vertices):
            return cols[:, :3].astype(np.uint8)
    return None


def _texture(mesh: trimesh.Trimesh) -> tuple[np.ndarray, Image.Image] | None:
    vis = mesh.visual
    if getattr(vis, "kind", None) != "texture" or vis.uv is None:
        return None
    uv = np.asarray(vis.uv, dtype=np.float64)
    if uv.shape != (len(mesh.vertices), 2):
        return None
    img = getattr(vis.material, "image", None)
    if img is None:
        img = getattr(vis.material, "baseColorTexture", None)
    if img is None:
        return None
    return uv, img


def ply_bytes(mesh_mm: trimesh.Trimesh, binary: bool = True, texture_file: str | None = None) -> bytes:
    """Serialise a mesh (already in mm) as BOP-style PLY with normals, colours or UVs. Deterministic."""
    verts = np.asarray(mesh_mm.vertices, dtype=np.float64)
    normals = np.asarray(mesh_mm.vertex_normals, dtype=np.float64)
    faces = np.asarray(mesh_mm.faces, dtype=np.int64)
    colors = _vertex_colors(mesh_mm)
    tex = _texture(mesh_mm) if texture_file is not None else None
    props: list[tuple[str, str]] = [
        ("x", "f4"),
        ("y", "f4"),
        ("z", "f4"),
        ("nx", "f4"),
        ("ny", "f4"),
        ("nz", "f4"),
    ]
    if colors is not None:
        props += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if tex is not None:
        props += [("texture_u", "f4"), ("texture_v", "f4")]
    ply_types = {"f4": "float", "u1": "uchar"}
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    if tex is not None:
        header.append(f"comment TextureFile {texture_file}")
    header.append(f"element vertex {len(verts)}")
    header += [f"property {ply_types[t]} {n}" for n, t in props]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    head = ("\n".join(header) + "\n").encode("ascii")

    vdt = np.dtype([(n, "<" + t) for n, t in props])
    v = np.zeros(len(verts), dtype=vdt)
    for i, n in enumerate("xyz"):
        v[n] = verts[:, i]
        v["n" + n] = normals[:, i]
    if colors is not None:
        for i, n in enumerate(("red", "green", "blue")):
            v[n] = colors[:, i]
    if tex is not None:
        v["texture_u"] = tex[0][:, 0]
        v["texture_v"] = tex[0][:, 1]
    if binary:
        f = np.zeros(len(faces), dtype=np.dtype([("n", "u1"), ("idx", "<i4", (3,))]))
        f["n"] = 3
        f["idx"] = faces
        return head + v.tobytes() + f.tobytes()
    out = io.StringIO()
    for row in v:
        out.write(" ".join(repr(float(x)) if isinstance(x, np.floating) else str(int(x)) for x in row) + "\n")
    for a, b, c in faces:
        out.write(f"3 {a} {b} {c}\n")
    return head + out.getvalue().encode("ascii")


def models_info_entry(model: ObjectModel) -> dict[str, Any]:
    """The ``models_info.json`` entry of a model, in millimetres (continuous axes normalised).

    Raises InputError when the model's diameter, bounding box or symmetries are not valid.
    """
    where = f"obj_id {model.obj_id}"
    if not (np.isfinite(model.diameter) and model.diameter > 0):
        raise InputError(f"{where}: expected a positive diameter, got {model.diameter!r}", field="diameter")
    lo = np.asarray(model.bbox_min, dtype=np.float64).reshape(-1)
    size = np.asarray(model.bbox_size, dtype=np.float64).reshape(-1)
    if lo.shape != (3,) or size.shape != (3,) or not np.all(np.isfinite(np.r_[lo, size])) or np.any(size < 0):
        raise InputError(f"{where}: expected finite (3,) bbox_min and bbox_size >= 0", field="bbox")
    entry: dict[str, Any] = {"diameter": float(model.diameter) * 1000.0}
    for i, ax in enumerate("xyz"):
        entry[f"min_{ax}"] = float(lo[i]) * 1000.0
        entry[f"size_{ax}"] = float(size[i]) * 1000.0
    disc = np.asarray(model.symmetries_discrete, dtype=np.float64).reshape(-1, 4, 4)
    if len(disc):
        syms = []
        for i, T in enumerate(disc):
            if not (rotation_error(T[:3, :3]) <= _SYM_TOL and np.allclose(T[3], [0, 0, 0, 1])):
                raise InputError(
                    f"{where}, entry {i}: not a rigid 4x4 transform", field="symmetries_discrete"
                )
            T_mm = T.copy()
            T_mm[:3, 3] *= 1000.0
            syms.append(T_mm.reshape(16).tolist())
        entry["symmetries_discrete"] = syms
    if model.symmetries_continuous:
        conts = []
        for i, (a, o) in enumerate(model.symmetries_continuous):
            a = np.asarray(a, dtype=np.float64).reshape(3)
            o = np.asarray(o, dtype=np.float64).reshape(3)
            norm = float(np.linalg.norm(a))
            if not (np.isfinite(norm) and norm > 1e-9 and np.all(np.isfinite(o))):
                raise InputError(
                    f"{where}, entry {i}: expected a non-zero axis and a finite offset",
                    field="symmetries_continuous",
                )
            conts.append({"axis": (a / norm).tolist(), "offset": (o * 1000.0).tolist()})
        entry["symmetries_continuous"] = conts
    return entry


def resample_for_evaluation(model: ObjectModel, max_edge_fraction: float = 0.05) -> ObjectModel:
    """The model as BOP's ``models_eval`` holds it: the surface resampled so vertices are dense.

    Vertex-based errors (ADD, ADI, MSSD, MSPD) average or maximise over vertices, so a
    low-poly mesh (a box has 8) must be subdivided until no edge is longer than
    ``max_edge_fraction`` x diameter. Geometry, diameter, bounding box and symmetries are unchanged;
    colours are dropped (evaluation does not use them).
    """
    if not 0.0 < max_edge_fraction <= 1.0:
        raise InputError(f"must be in (0, 1], got {max_edge_fraction}", field="max_edge_fraction")
    vertices, faces = trimesh.remesh.subdivide_to_size(
        model.mesh.vertices, model.mesh.faces, max_edge=max_edge_fraction * model.diameter, max_iter=30
    )
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=True)
    return dataclasses.replace(model, mesh=mesh, path=None)


def write_models(models_dir: str | Path, models: Sequence[ObjectModel], binary: bool = True) -> None:
    """Write ``obj_{id:06d}.ply`` (mm, with normals and vertex colours or texture) and ``models_info.json``.

    Textured meshes also get ``obj_{id:06d}.png`` named in a ``comment TextureFile`` line.
    All files are written atomically and deterministically.
    """
    models_dir = Path(models_dir)
    seen: set[int] = set()
    info: dict[int, Any] = {}
    for m in models:
        if m.obj_id in seen:
            raise InputError(f"obj_id {m.obj_id} is given twice", field="models")
        seen.add(m.obj_id)
        mesh_mm = m.mesh.copy()
        mesh_mm.apply_scale(1000.0)
        tex = _texture(m.mesh)
        tex_name = f"obj_{m.obj_id:06d}.png" if tex is not None else None
        if tex is not None:
            buf = io.BytesIO()
            tex[1].save(buf, format="PNG", compress_level=6, optimize=False)
            atomic_write_bytes(models_dir / tex_name, buf.getvalue())
        atomic_write_bytes(models_dir / model_filename(m.obj_id), ply_bytes(mesh_mm, binary, tex_name))
        info[m.obj_id] = models_info_entry(m)
    write_bop_json(models_dir / MODELS_INFO, info)
