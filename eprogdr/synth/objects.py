"""The built-in demo objects: six coloured meshes (metres) with exact BOP symmetry annotations.

Each object is built from ``trimesh.creation`` primitives (plus one hand-made tube arc, because
``revolve(cap=True)`` needs shapely, which is not installed) and coloured with vertex colours.
The model frame follows BOP (Hodaň et al., ECCV 2018; ``docs/bop.md``): Z up for the standing object,
origin at the centre
of the 3D bounding box. Symmetries are written from the construction, not detected:
trimesh's ``mesh.symmetry`` is only a hint.

=====  ================  ==========================================================
id     name              what makes it hard
=====  ================  ==========================================================
1      drill             nothing: asymmetric, textured (procedural colour pattern)
2      tless_connector   texture-less asymmetric (one grey, geometry only)
3      box               three 180-degree flips (three different extents)
4      four_boss_plate   4-fold: rotations by 90/180/270 degrees about z (no flip)
5      bottle            continuous rotation about z
6      mug               none, but the handle hides behind the body in some views
=====  ================  ==========================================================

Everything is deterministic: no randomness, no downloads.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import trimesh

from eprogdr.bop.records import ObjectModel
from eprogdr.errors import InputError

DEMO_OBJECT_NAMES: dict[int, str] = {
    1: "drill",
    2: "tless_connector",
    3: "box",
    4: "four_boss_plate",
    5: "bottle",
    6: "mug",
}

_Z = np.array([0.0, 0.0, 1.0])


def _rot(axis: str, angle: float) -> np.ndarray:
    """(4, 4) rotation by ``angle`` radians about the model x, y or z axis, rounded to exact 0/±1."""
    vec = {"x": [1.0, 0.0, 0.0], "y": [0.0, 1.0, 0.0], "z": [0.0, 0.0, 1.0]}[axis]
    T = trimesh.transformations.rotation_matrix(angle, vec)
    # Quarter turns must be exact so that the annotated transforms are exact too.
    T[np.abs(T) < 1e-12] = 0.0
    return T


def _translate(x: float, y: float, z: float) -> np.ndarray:
    return trimesh.transformations.translation_matrix([x, y, z])


def _paint(mesh: trimesh.Trimesh, rgb: tuple[int, int, int]) -> trimesh.Trimesh:
    mesh.visual.vertex_colors = np.array([*rgb, 255], dtype=np.uint8)
    return mesh


def _tube_arc(
    center: np.ndarray,
    major_radius: float,
    minor_radius: float,
    angle0: float,
    angle1: float,
    major_sections: int = 24,
    minor_sections: int = 16,
) -> trimesh.Trimesh:
    """A closed tube of circular section swept along an arc in the model xz-plane.

    The arc is ``center + major_radius * (cos a, 0, sin a)`` for a in [angle0, angle1]; both ends
    are closed by triangle fans, so the result is a watertight volume.
    """
    a = np.linspace(angle0, angle1, major_sections + 1)
    phi = np.arange(minor_sections) * (2.0 * np.pi / minor_sections)
    radial = np.stack([np.cos(a), np.zeros_like(a), np.sin(a)], axis=1)  # (A, 3)
    ring = major_radius + minor_radius * np.cos(phi)  # (P,)
    pts = (
        center[None, None, :]
        + ring[None, :, None] * radial[:, None, :]
        + (minor_radius * np.sin(phi))[None, :, None] * np.array([0.0, 1.0, 0.0])
    )  # (A, P, 3)
    n_a, n_p = pts.shape[:2]
    verts = pts.reshape(-1, 3)
    idx = np.arange(n_a * n_p).reshape(n_a, n_p)
    i0 = idx[:-1, :]
    i1 = idx[1:, :]
    j0 = np.roll(idx[:-1, :], -1, axis=1)
    j1 = np.roll(idx[1:, :], -1, axis=1)
    faces = np.concatenate(
        [np.stack([i0, i1, j1], -1).reshape(-1, 3), np.stack([i0, j1, j0], -1).reshape(-1, 3)]
    )
    c0 = len(verts)
    c1 = c0 + 1
    verts = np.vstack([verts, pts[0].mean(0), pts[-1].mean(0)])
    cap0 = np.stack([np.full(n_p, c0), np.roll(idx[0], -1), idx[0]], -1)
    cap1 = np.stack([np.full(n_p, c1), idx[-1], np.roll(idx[-1], -1)], -1)
    mesh = trimesh.Trimesh(verts, np.concatenate([faces, cap0, cap1]), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _centre(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Move the origin to the centre of the 3D bounding box (BOP model frame)."""
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


def _diameter(vertices: np.ndarray) -> float:
    """Largest distance between any two vertices, exactly: it is attained on the convex hull."""
    hull = trimesh.convex.convex_hull(vertices).vertices
    best = 0.0
    for start in range(0, len(hull), 512):
        chunk = hull[start : start + 512]
        d2 = ((chunk[:, None, :] - hull[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d2.max()))
    return float(np.sqrt(best))


def _model(
    obj_id: int,
    mesh: trimesh.Trimesh,
    discrete: list[np.ndarray],
    continuous: tuple[tuple[np.ndarray, np.ndarray], ...] = (),
) -> ObjectModel:
    bounds = mesh.bounds
    return ObjectModel(
        obj_id=obj_id,
        mesh=mesh,
        diameter=_diameter(mesh.vertices),
        bbox_min=bounds[0].copy(),
        bbox_size=(bounds[1] - bounds[0]).copy(),
        symmetries_discrete=np.asarray(discrete, dtype=np.float64).reshape(-1, 4, 4),
        symmetries_continuous=continuous,
        path=None,
    )


def _drill() -> ObjectModel:
    """Cordless-drill-like composite with a procedural colour pattern (asymmetric)."""
    housing = trimesh.creation.cylinder(0.021, 0.11, sections=40, transform=_rot("y", np.pi / 2))
    chuck = trimesh.creation.cone(
        0.013, 0.03, sections=32, transform=_translate(0.054, 0, 0) @ _rot("y", np.pi / 2)
    )
    handle = trimesh.creation.box((0.03, 0.034, 0.075), transform=_translate(-0.022, 0, -0.052))
    battery = trimesh.creation.box((0.07, 0.05, 0.022), transform=_translate(-0.012, 0, -0.098))
    trigger = trimesh.creation.box((0.012, 0.012, 0.02), transform=_translate(0.0, 0, -0.028))
    parts = [housing, chuck, handle, battery, trigger]
    part_colours = np.array(
        [[235, 120, 20], [90, 90, 95], [30, 30, 35], [30, 80, 200], [200, 30, 30]], dtype=np.float64
    )
    dense = []
    for part in parts:
        # Vertex colours need vertices at texture resolution: split edges to <= 4 mm.
        v, f = trimesh.remesh.subdivide_to_size(part.vertices, part.faces, max_edge=0.004)
        dense.append(trimesh.Trimesh(v, f, process=False))
    mesh = trimesh.util.concatenate(dense)
    labels = np.concatenate([np.full(len(p.vertices), i) for i, p in enumerate(dense)])
    _centre(mesh)
    x, y, z = mesh.vertices.T
    base = part_colours[labels]
    # Checker of 1.5 cm cells plus stripes along x: breaks every mirror and rotation.
    checker = (np.floor(x / 0.015) + np.floor(y / 0.015) + np.floor(z / 0.015)) % 2
    stripes = (np.floor((x + 0.5) / 0.01) % 3 == 0).astype(np.float64)
    colour = base * (0.65 + 0.35 * checker[:, None])
    yellow = np.array([250.0, 220.0, 40.0])
    on_housing = labels == 0
    colour[on_housing] = np.where(stripes[on_housing, None] > 0, yellow, colour[on_housing])
    # A white "logo" patch on the +y side of the housing only.
    logo = on_housing & (y > 0.012) & (np.abs(x - 0.01) < 0.015)
    colour[logo] = 245.0
    mesh.visual.vertex_colors = np.concatenate(
        [np.clip(colour, 0, 255).astype(np.uint8), np.full((len(colour), 1), 255, np.uint8)], axis=1
    )
    return _model(1, mesh, [])


def _tless_connector() -> ObjectModel:
    """Texture-less industrial part: block, off-centre boss, partial rib, side pin (asymmetric)."""
    grey = (150, 150, 150)
    block = trimesh.creation.box((0.08, 0.06, 0.03))
    boss = trimesh.creation.cylinder(0.012, 0.022, sections=40, transform=_translate(0.02, 0.01, 0.024))
    rib = trimesh.creation.box((0.015, 0.04, 0.016), transform=_translate(-0.027, -0.01, 0.022))
    pin = trimesh.creation.cylinder(
        0.006, 0.025, sections=24, transform=_translate(0.05, -0.015, -0.005) @ _rot("y", np.pi / 2)
    )
    mesh = trimesh.util.concatenate([_paint(p, grey) for p in (block, boss, rib, pin)])
    return _model(2, _centre(mesh), [])


def _box() -> ObjectModel:
    """Cardboard-coloured box with three different extents: symmetric under three 180° flips."""
    mesh = _paint(trimesh.creation.box((0.12, 0.08, 0.045)), (190, 150, 100))
    flips = [_rot("x", np.pi), _rot("y", np.pi), _rot("z", np.pi)]
    return _model(3, _centre(mesh), flips)


def _four_boss_plate() -> ObjectModel:
    """Square plate with four corner bosses and a centre boss, all on top: 4-fold about z only.

    The bosses sit on the top face only, so the 180° flips about x or y (which swap top and
    bottom) are not symmetries. Cylinder sections are a multiple of 4 so that a quarter turn maps
    each boss's vertices onto another boss's vertices exactly.
    """
    colour = (110, 130, 160)
    plate = trimesh.creation.box((0.1, 0.1, 0.012))
    parts = [plate]
    # Bosses overlap the plate by 1 mm so no boss face is coplanar with the plate top.
    boss_h = 0.016
    zc = 0.006 - 0.001 + boss_h / 2
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        parts.append(
            trimesh.creation.cylinder(
                0.01, boss_h, sections=32, transform=_translate(0.032 * sx, 0.032 * sy, zc)
            )
        )
    parts.append(
        trimesh.creation.cylinder(
            0.018, 0.009, sections=32, transform=_translate(0, 0, 0.006 - 0.001 + 0.0045)
        )
    )
    mesh = _centre(trimesh.util.concatenate([_paint(p, colour) for p in parts]))
    quarter_turns = [_rot("z", k * np.pi / 2) for k in (1, 2, 3)]
    return _model(4, mesh, quarter_turns)


def _bottle() -> ObjectModel:
    """Bottle of revolution (green glass, white label, red cap): continuous symmetry about z.

    Colours depend on height only, so the texture keeps the rotational symmetry.
    """
    # (radius, z) profile, from the axis at the bottom to the axis at the top; pairs of points
    # 0.5 mm apart at the label and cap edges keep the colour bands sharp (vertex colours blend
    # linearly along each triangle).
    profile = np.array(
        [
            [0.0, 0.0],
            [0.03, 0.0],
            [0.032, 0.004],
            [0.032, 0.0395],
            [0.032, 0.04],
            [0.032, 0.1],
            [0.032, 0.1005],
            [0.032, 0.118],
            [0.024, 0.135],
            [0.014, 0.15],
            [0.0125, 0.16],
            [0.0135, 0.1605],
            [0.0135, 0.18],
            [0.0, 0.18],
        ]
    )
    mesh = trimesh.creation.revolve(profile, sections=64)
    z = mesh.vertices[:, 2]
    colour = np.tile(np.array([40, 120, 60], dtype=np.uint8), (len(z), 1))
    colour[(z >= 0.04 - 1e-9) & (z <= 0.1 + 1e-9)] = (235, 235, 225)
    colour[z >= 0.1605 - 1e-9] = (200, 30, 30)
    mesh.visual.vertex_colors = np.concatenate([colour, np.full((len(z), 1), 255, np.uint8)], axis=1)
    mesh = _centre(mesh)
    return _model(5, mesh, [], ((_Z.copy(), np.zeros(3)),))


def _mug() -> ObjectModel:
    """Hollow mug with a handle (no symmetry); the handle is hidden behind the body from -x.

    The handle is a tube arc whose points all lie at x >= 0.037 m with |y| <= 6 mm, i.e. inside
    the 6 mm wall or outside the body, never in the cavity; its capped ends sit inside the wall.
    """
    profile = np.array([[0.0, 0.0], [0.04, 0.0], [0.04, 0.095], [0.034, 0.095], [0.034, 0.008], [0.0, 0.008]])
    body = trimesh.creation.revolve(profile, sections=64)
    handle = _tube_arc(np.array([0.037, 0.0, 0.05]), 0.025, 0.006, -np.pi / 2, np.pi / 2)
    colour = (70, 110, 190)
    mesh = _centre(trimesh.util.concatenate([_paint(body, colour), _paint(handle, colour)]))
    return _model(6, mesh, [])


_BUILDERS: dict[int, Callable[[], ObjectModel]] = {
    1: _drill,
    2: _tless_connector,
    3: _box,
    4: _four_boss_plate,
    5: _bottle,
    6: _mug,
}


def demo_object(obj_id: int) -> ObjectModel:
    """The demo object with this id (1..6, see ``DEMO_OBJECT_NAMES``), freshly built."""
    if obj_id not in _BUILDERS:
        raise InputError(
            f"unknown demo object id {obj_id!r}; expected one of {sorted(_BUILDERS)}", field="obj_id"
        )
    return _BUILDERS[obj_id]()


def demo_objects() -> list[ObjectModel]:
    """All demo objects, ordered by obj_id (1..6). Deterministic; builds in well under a second."""
    return [demo_object(i) for i in sorted(_BUILDERS)]
