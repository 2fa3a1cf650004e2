"""Symmetries of a mesh found from its surface, and declared symmetries checked against it.

A rigid transform T is a symmetry when it maps the surface onto itself. It is measured on surface
samples (seeded, so every answer is deterministic): a dense reference sample in a KD-tree
(``scipy.spatial.cKDTree``) and a sparser query sample P; the distance of T is the symmetric Chamfer
distance ``(mean d(T P) + mean d(T^-1 P)) / 2``, ``d`` the distance to the nearest reference
sample. Under a true symmetry, T P is one more uniform sample of the same surface, so its distance
is that of the identity (the sampling's own spacing, ``baseline``); the *excess* over the baseline
is what the transform moves the surface off itself, on average, and is compared with a tolerance
relative to the diameter.

- :func:`suggest_symmetries` tests the rotations that map principal axes onto themselves or each
  other: every rotation of the cube's group (180° about each axis, 90° about an axis, 120° about a
  diagonal, ...) in three candidate frames (the model's axes, the surface's principal axes, its
  oriented bounding box) about the surface centroid, and a continuous symmetry about each of their
  axes (five generic angles). Tolerance :data:`SUGGEST_TOL` (strict: a suggestion is a true one).
- :func:`check_symmetries` refuses (InputError naming the object, the symmetry and the distance) a
  declared symmetry whose excess is above :data:`CHECK_TOL` (lenient: BOP annotations ignore small
  details, such as a thread or an engraving, so only a transform that moves a large part of the
  surface is refused).
"""

from __future__ import annotations

import hashlib
import itertools
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from eprogdr.bop.records import ObjectModel
from eprogdr.errors import InputError

#: Query and reference samples of the surface: a few thousand queries keep a check to milliseconds.
QUERY_SAMPLES = 3000
REFERENCE_SAMPLES = 20000
#: Excess distance, as a fraction of the diameter, under which a candidate is suggested.
SUGGEST_TOL = 0.002
#: Excess distance, as a fraction of the diameter, above which a declared symmetry is refused.
CHECK_TOL = 0.01
#: Angles (rad) at which a continuous symmetry is tested: no multiple of 2 pi / n for small n.
CONTINUOUS_TEST_ANGLES = (0.41, 1.37, 2.23, 3.05, 4.46)
_ANGLE_TOL = 1e-3  # rad: two rotations closer than this are the same candidate


@dataclass(frozen=True)
class SurfaceSamples:
    """Surface samples of a mesh and the distances that the tests compare (units of the mesh)."""

    tree: cKDTree
    query: np.ndarray  # (N, 3)
    baseline: float  # mean distance of the query samples to the reference ones
    centroid: np.ndarray  # (3,) area-weighted centroid of the surface
    diameter: float  # the largest distance between two vertices (BOP's), mesh units

    def distance(self, T: np.ndarray, n: int | None = None) -> float:
        """Symmetric Chamfer distance of the surface moved by the 4x4 ``T`` to the surface (on the
        first ``n`` query samples, or all). Nearest distances are searched up to a tenth of the
        diameter (a farther point counts as that far): enough to tell a symmetry, and fast."""
        T = np.asarray(T, dtype=np.float64)
        R, t = T[:3, :3], T[:3, 3]
        q = self.query if n is None else self.query[:n]
        cap = 0.1 * self.diameter
        total = 0.0
        for pts in (q @ R.T + t, (q - t) @ R):  # T p and T^-1 p = R^T (p - t)
            d, _ = self.tree.query(pts, distance_upper_bound=cap, workers=1)
            total += float(np.mean(np.minimum(d, cap)))
        return 0.5 * total

    def excess(self, T: np.ndarray, limit: float | None = None) -> float:
        """:meth:`distance` minus the sampling's own (the identity's), never negative. With ``limit``,
        a transform already far above it on a tenth of the samples is not measured on the rest."""
        if limit is not None:
            rough = self.distance(T, len(self.query) // 10) - self.baseline
            if rough > 3.0 * limit + self.baseline:
                return max(0.0, rough)
        return max(0.0, self.distance(T) - self.baseline)


def _as_mesh(mesh: trimesh.Trimesh | ObjectModel) -> trimesh.Trimesh:
    return mesh.mesh if isinstance(mesh, ObjectModel) else mesh


_CACHE: OrderedDict[str, SurfaceSamples] = OrderedDict()
_CACHE_SIZE = 32


def surface_samples(mesh: trimesh.Trimesh | ObjectModel) -> SurfaceSamples:
    """The samples of ``mesh`` (cached by its vertices and faces: reading a dataset again is free)."""
    m = _as_mesh(mesh)
    verts = np.ascontiguousarray(m.vertices, dtype=np.float64)
    faces = np.ascontiguousarray(m.faces, dtype=np.int64)
    key = hashlib.sha1(verts.tobytes() + b"|" + faces.tobytes()).hexdigest()
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
        return hit
    plain = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
    areas = plain.area_faces
    if not (len(faces) and np.isfinite(areas).all() and areas.sum() > 0):
        raise InputError("the mesh has no surface (no triangle of positive area)", field="mesh")
    ref, _ = trimesh.sample.sample_surface(plain, REFERENCE_SAMPLES, seed=0)
    query, _ = trimesh.sample.sample_surface(plain, QUERY_SAMPLES, seed=1)
    tree = cKDTree(ref)
    d0, _ = tree.query(query, workers=1)
    centroid = (plain.triangles_center * areas[:, None]).sum(0) / areas.sum()
    from eprogdr.bop.models import compute_diameter  # (models imports this module)

    out = SurfaceSamples(tree, query, float(np.mean(d0)), centroid, compute_diameter(verts))
    _CACHE[key] = out
    if len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return out


# ---------------------------------------------------------------------------------------------
# candidates


def _cube_group() -> np.ndarray:
    """The 23 rotations (not the identity) that map the coordinate axes onto each other: (23, 3, 3)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            S = np.zeros((3, 3))
            for i, j in enumerate(perm):
                S[i, j] = signs[i]
            if np.linalg.det(S) > 0 and not np.allclose(S, np.eye(3)):
                out.append(S)
    return np.stack(out)


_CUBE = _cube_group()


def _second_moment_axes(mesh: trimesh.Trimesh, centroid: np.ndarray) -> np.ndarray:
    """Principal axes (columns) of the surface's area-weighted second moment about ``centroid``.

    Exact per triangle: the integral of x x^T over a triangle of area A is A/12 (sum v v^T + s s^T),
    s the sum of its vertices.
    """
    tri = np.asarray(mesh.triangles, dtype=np.float64) - centroid  # (F, 3, 3)
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    s = tri.sum(1)
    M = np.einsum("f,fvi,fvj->ij", area, tri, tri) + np.einsum("f,fi,fj->ij", area, s, s)
    _, vecs = np.linalg.eigh(M)
    if np.linalg.det(vecs) < 0:
        vecs[:, 0] = -vecs[:, 0]
    return vecs


def _frames(mesh: trimesh.Trimesh, centroid: np.ndarray) -> list[np.ndarray]:
    """Candidate axis frames (3x3, axes as columns, det +1): model axes, principal axes, OBB axes."""
    frames = [np.eye(3), _second_moment_axes(mesh, centroid)]
    try:
        T_obb, _ = trimesh.bounds.oriented_bounds(mesh)
        R = np.asarray(T_obb, dtype=np.float64)[:3, :3].T  # oriented_bounds maps the mesh to the box
        if np.linalg.det(R) < 0:
            R[:, 0] = -R[:, 0]
        frames.append(R)
    except Exception:  # noqa: BLE001 - a flat or degenerate hull has no oriented box; the others remain
        pass
    return frames


def _clean(R: np.ndarray) -> np.ndarray:
    """Entries within 1e-9 of 0 or +-1 snapped (a rotation of the model's axes reads as written)."""
    R = R.copy()
    for v in (0.0, 1.0, -1.0):
        R[np.abs(R - v) < 1e-9] = v
    return R


def _about(R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centre - R @ centre
    return T


def _angle_between(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def _rotation_axis(R: np.ndarray) -> np.ndarray:
    """Unit axis of a rotation, sign: largest component > 0 (any unit vector for the identity)."""
    w, v = np.linalg.eig(R)
    axis = np.real(v[:, np.argmin(np.abs(w - 1.0))])
    axis = axis / np.linalg.norm(axis)
    return axis if axis[np.argmax(np.abs(axis))] > 0 else -axis


def _axis_angle(R: np.ndarray) -> tuple[np.ndarray, float]:
    """(unit axis with its largest component > 0, angle in [0, 2 pi)) of a rotation about it."""
    axis = _rotation_axis(R)
    cos = (np.trace(R) - 1.0) / 2.0
    sin = 0.5 * float(axis @ np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]))
    return axis, float(np.arctan2(sin, cos) % (2.0 * np.pi))


def describe_axis(axis: np.ndarray) -> str:
    """'x', '-z', or '(0.707, 0.707, 0)'."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    for i, name in enumerate("xyz"):
        if abs(abs(axis[i]) - 1.0) < 1e-6:
            return name if axis[i] > 0 else "-" + name
    return "(" + ", ".join(f"{v:.3g}" for v in axis + 0.0) + ")"


def _nearest_on_axis(axis: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The point of the line through ``point`` along unit ``axis`` nearest the origin."""
    return point - axis * float(axis @ point)


def describe_transform(T: np.ndarray, unit_to_mm: float = 1000.0) -> str:
    """'180° about x', '270° about z' (right-handed), with the point it turns about when not the
    origin (mm)."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    axis, angle = _axis_angle(R)
    if angle < 1e-6 or 2.0 * np.pi - angle < 1e-6:
        return f"a translation by {np.round(t * unit_to_mm, 3).tolist()} mm"
    # A point c of the axis solves (I - R) c = t (exactly when T is a rotation about a line).
    c, *_ = np.linalg.lstsq(np.eye(3) - R, t, rcond=None)
    c = _nearest_on_axis(axis, c)
    text = f"{np.degrees(angle):.4g}° about {describe_axis(axis)}"
    if np.linalg.norm(c) * unit_to_mm > 1e-3:
        text += f" through {np.round(c * unit_to_mm, 3).tolist()} mm"
    return text


# ---------------------------------------------------------------------------------------------
# suggestion


@dataclass(frozen=True)
class SymmetrySuggestion:
    """Symmetries found on a mesh, in the mesh's units (metres for an ObjectModel).

    discrete: (S, 4, 4) transforms without the identity, as ``ObjectModel.symmetries_discrete``;
    continuous: (axis, offset) pairs, as ``ObjectModel.symmetries_continuous``; distances: the
    excess distance (mesh units) measured for each discrete one then each continuous one (its
    worst test angle); diameter: the diameter the tolerance was relative to.
    """

    discrete: np.ndarray
    continuous: tuple[tuple[np.ndarray, np.ndarray], ...]
    distances: tuple[float, ...]
    diameter: float

    @property
    def found(self) -> bool:
        """Whether any symmetry was found."""
        return bool(len(self.discrete) or self.continuous)

    def describe(self, unit_to_mm: float = 1000.0) -> list[str]:
        """One phrase per symmetry: '180° about x', 'continuous about z'."""
        out = [describe_transform(T, unit_to_mm) for T in self.discrete]
        for axis, offset in self.continuous:
            text = f"continuous about {describe_axis(axis)}"
            if np.linalg.norm(offset) * unit_to_mm > 1e-3:
                text += f" through {np.round(np.asarray(offset) * unit_to_mm, 3).tolist()} mm"
            out.append(text)
        return out

    def models_info_fields(self, unit_to_mm: float = 1000.0) -> dict[str, Any]:
        """``symmetries_discrete`` / ``symmetries_continuous`` as a models_info.json entry holds them
        (millimetres; ``unit_to_mm`` is 1000 for a mesh in metres, 1 for one in millimetres)."""
        fields: dict[str, Any] = {}
        if len(self.discrete):
            rows = []
            for T in self.discrete:
                T_mm = np.array(T, dtype=np.float64)
                T_mm[:3, 3] *= unit_to_mm
                rows.append([round(float(v), 9) + 0.0 for v in T_mm.reshape(16)])
            fields["symmetries_discrete"] = rows
        if self.continuous:
            fields["symmetries_continuous"] = [
                {
                    "axis": [round(float(v), 9) + 0.0 for v in a],
                    "offset": [round(float(v) * unit_to_mm, 6) + 0.0 for v in o],
                }
                for a, o in self.continuous
            ]
        return fields


def _continuous_excess(
    samples: SurfaceSamples, axis: np.ndarray, offset: np.ndarray, limit: float | None = None
) -> tuple[float, float]:
    """(worst excess, its angle) of rotations about the line through ``offset`` along ``axis``;
    with ``limit``, stops at the first angle above it."""
    worst, at = 0.0, CONTINUOUS_TEST_ANGLES[0]
    for angle in CONTINUOUS_TEST_ANGLES:
        e = samples.excess(_about(_axis_rotation(axis, angle), offset), limit)
        if e > worst:
            worst, at = e, angle
        if limit is not None and worst > limit:
            break
    return worst, at


def suggest_symmetries(
    mesh: trimesh.Trimesh | ObjectModel, tolerance: float = SUGGEST_TOL
) -> SymmetrySuggestion:
    """The symmetries of a mesh's geometry (texture is not looked at), found by testing candidates.

    Candidates are every rotation mapping the axes of a candidate frame (the model's axes, the
    surface's principal axes, its oriented bounding box) onto themselves or each other, about the
    surface centroid: 180° about each axis, 90° about an axis (found where two extents are equal),
    120° about a diagonal and 180° about a face diagonal (a cube); and a continuous symmetry about
    each frame axis (tested at five angles). A candidate whose excess Chamfer distance (the module
    docstring) is at most ``tolerance`` x diameter is kept. With a continuous symmetry, discrete ones
    that it covers (a rotation about its axis, or one that differs from a kept one by such a
    rotation) are dropped, as BOP's ``symmetries_discrete`` + ``symmetries_continuous`` compose them.
    Takes a fraction of a second for a mesh of some thousand faces.

    Texture can break a geometric symmetry: for a textured object, keep only the suggestions that
    also map its texture onto itself.
    """
    m = _as_mesh(mesh)
    samples = surface_samples(m)
    limit = tolerance * samples.diameter
    c = samples.centroid
    if np.linalg.norm(c) < 1e-9 * max(samples.diameter, 1e-12):
        c = np.zeros(3)
    frames = _frames(m, c)

    # continuous symmetries about the frames' axes
    continuous: list[tuple[np.ndarray, np.ndarray, float]] = []
    tested_axes: list[np.ndarray] = []
    for F in frames:
        for k in range(3):
            axis = _clean(F[:, k] if F[:, k][np.argmax(np.abs(F[:, k]))] > 0 else -F[:, k])
            if any(abs(abs(float(axis @ a)) - 1.0) < 1e-6 for a in tested_axes):
                continue
            tested_axes.append(axis)
            e, _ = _continuous_excess(samples, axis, c, limit)
            if e <= limit:
                continuous.append((axis, _clean(_nearest_on_axis(axis, c)), e))

    def on_continuous_axis(D: np.ndarray) -> bool:
        return any(abs(abs(float(_rotation_axis(D) @ a)) - 1.0) < 1e-6 for a, _, _ in continuous)

    def covered(R: np.ndarray, kept: Sequence[np.ndarray]) -> bool:
        """R is the identity or a kept rotation, or (with a continuous symmetry) one of them composed
        with a rotation about its axis."""
        for K in [np.eye(3), *kept]:
            D = R @ K.T
            if _angle_between(D, np.eye(3)) < _ANGLE_TOL or (continuous and on_continuous_axis(D)):
                return True
        return False

    kept: list[np.ndarray] = []
    tested: list[np.ndarray] = []
    distances: list[float] = []
    for F in frames:
        for S in _CUBE:
            R = _clean(F @ S @ F.T)
            if covered(R, kept) or any(_angle_between(R, K) < _ANGLE_TOL for K in tested):
                continue
            tested.append(R)
            e = samples.excess(_about(R, c), limit)
            if e <= limit:
                kept.append(R)
                distances.append(e)
    discrete = np.stack([_clean(_about(R, c)) for R in kept]) if kept else np.zeros((0, 4, 4))
    return SymmetrySuggestion(
        discrete=discrete,
        continuous=tuple((a, o) for a, o, _ in continuous),
        distances=tuple(distances) + tuple(e for _, _, e in continuous),
        diameter=samples.diameter,
    )


# ---------------------------------------------------------------------------------------------
# checking declared symmetries


def check_symmetries(
    model: ObjectModel,
    *,
    path: str | Path | None = None,
    tolerance: float = CHECK_TOL,
    unit_to_mm: float = 1000.0,
) -> None:
    """Refuse (InputError naming the object, the symmetry and the measured distance) a declared
    symmetry of ``model`` that does not map its mesh onto itself (excess distance above
    ``tolerance`` x diameter; the module docstring). ``path`` is the file that declared them."""
    disc = np.asarray(model.symmetries_discrete, dtype=np.float64).reshape(-1, 4, 4)
    if not len(disc) and not model.symmetries_continuous:
        return
    where = f"obj_id {model.obj_id}"
    try:
        samples = surface_samples(model)
    except InputError as e:
        field = "symmetries_discrete" if len(disc) else "symmetries_continuous"
        raise InputError(f"{where}: {e.detail}; it cannot have symmetries", path=path, field=field) from None
    limit = tolerance * samples.diameter

    def refuse(field: str, i: int, what: str, e: float) -> None:
        raise InputError(
            f"{where}, entry {i} ({what}) does not map the mesh onto itself: it moves the surface "
            f"{e * unit_to_mm:.3g} mm off itself on average ({100 * e / samples.diameter:.2g}% of the "
            f"diameter {samples.diameter * unit_to_mm:.4g} mm; at most {100 * tolerance:.2g}% is "
            "accepted); remove it or correct it (suggest_symmetries lists the mesh's symmetries)",
            path=path,
            field=field,
        )

    for i, T in enumerate(disc):
        e = samples.excess(T, limit)
        if e > limit:
            refuse("symmetries_discrete", i, describe_transform(T, unit_to_mm), e)
    for i, (axis, offset) in enumerate(model.symmetries_continuous):
        axis = np.asarray(axis, dtype=np.float64)
        offset = np.asarray(offset, dtype=np.float64)
        e, angle = _continuous_excess(samples, axis, offset, limit)
        if e > limit:
            what = f"continuous about {describe_axis(axis)}, tested at {np.degrees(angle):.4g}°"
            refuse("symmetries_continuous", i, what, e)
