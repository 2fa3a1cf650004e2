"""Symmetry expansion (the bop_toolkit's get_symmetry_transformations) on hand cases and against a loop
transcription."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from eprogdr.bop import ObjectModel, compute_diameter, symmetry_transforms
from eprogdr.bop.symmetry import continuous_steps
from eprogdr.errors import InputError
from eprogdr.geometry import make_pose, rotation_error, so3_exp, transform_points


def _model(mesh, disc=(), cont=()) -> ObjectModel:
    disc = np.asarray(disc, dtype=np.float64).reshape(-1, 4, 4)
    lo, hi = mesh.bounds
    return ObjectModel(1, mesh, compute_diameter(mesh.vertices), lo, hi - lo, disc, tuple(cont))


def _flip(axis: int) -> np.ndarray:
    d = -np.ones(3)
    d[axis] = 1.0
    return make_pose(np.diag(d), np.zeros(3))


def _reference(model: ObjectModel, step: float) -> np.ndarray:
    """The toolkit's nested loops, written out one transform at a time."""
    disc = [np.eye(4)] + list(model.symmetries_discrete)
    cont = []
    for axis, offset in model.symmetries_continuous:
        n = int(np.ceil(np.pi / step))
        for i in range(n):
            a = np.asarray(axis) / np.linalg.norm(axis)
            R = so3_exp(a * (i * 2.0 * np.pi / n))
            cont.append(make_pose(R, -R @ offset + offset))
    if not cont:
        return np.stack(disc)
    return np.stack([C @ D for D in disc for C in cont])


def test_box_with_flips():
    box = trimesh.creation.box((0.1, 0.06, 0.04))
    model = _model(box, [_flip(2), _flip(0), _flip(1)])
    S = symmetry_transforms(model)
    assert S.shape == (4, 4, 4)
    np.testing.assert_array_equal(S[0], np.eye(4))
    tree = cKDTree(box.vertices)
    for T in S:  # each maps the box's vertex set onto itself
        d, _ = tree.query(transform_points(T, box.vertices))
        assert d.max() < 1e-12


def test_no_symmetry_is_identity():
    S = symmetry_transforms(_model(trimesh.creation.box((0.1, 0.06, 0.04))))
    np.testing.assert_array_equal(S, np.eye(4)[None])


def test_cylinder_count_and_step():
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.2, sections=64)
    model = _model(cyl, cont=[(np.array([0.0, 0.0, 1.0]), np.zeros(3))])
    S = symmetry_transforms(model)
    assert continuous_steps(0.01) == 315 and S.shape == (315, 4, 4)
    np.testing.assert_allclose(S[0], np.eye(4), atol=1e-15)
    pts = np.asarray(cyl.vertices)
    moved = transform_points(S, pts)  # (S, N, 3)
    step = np.linalg.norm(np.diff(moved, axis=0, append=moved[:1]), axis=-1).max(axis=1)
    assert step.max() <= 0.01 * model.diameter  # the farthest vertex moves at most 1% of the diameter
    angles = np.arctan2(S[:, 1, 0], S[:, 0, 0]) % (2 * np.pi)
    np.testing.assert_allclose(np.diff(angles), 2 * np.pi / 315, atol=1e-12)


def test_offset_axis_rotates_about_the_line():
    axis, offset = np.array([0.0, 2.0, 0.0]), np.array([0.01, 0.0, -0.02])  # axis not unit: normalised
    model = _model(trimesh.creation.box((0.1, 0.1, 0.1)), cont=[(axis, offset)])
    S = symmetry_transforms(model, max_sym_disc_step=0.1)
    assert len(S) == math.ceil(math.pi / 0.1)
    on_axis = offset + np.outer([-1.0, 0.5, 3.0], [0, 1, 0])
    np.testing.assert_allclose(
        transform_points(S, on_axis), np.broadcast_to(on_axis, (len(S), 3, 3)), atol=1e-15
    )
    assert np.all(rotation_error(S[:, :3, :3]) < 1e-12)


def test_matches_toolkit_loops_combined():
    rng = np.random.default_rng(0)
    box = trimesh.creation.box((0.1, 0.06, 0.04))
    disc = [make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 0.01) for _ in range(2)]
    cont = [
        (np.array([0.0, 0.0, 1.0]), np.array([0.001, 0.0, 0.0])),
        (rng.normal(size=3), rng.normal(size=3) * 0.01),
    ]
    model = _model(box, disc, cont)
    S = symmetry_transforms(model, max_sym_disc_step=0.2)
    ref = _reference(model, 0.2)
    n = math.ceil(math.pi / 0.2)
    assert S.shape == (3 * 2 * n, 4, 4) == ref.shape  # continuous entries are concatenated, not composed
    np.testing.assert_allclose(S, ref, atol=1e-12)
    np.testing.assert_allclose(S[0], np.eye(4), atol=1e-15)
    # discrete-major: the block of the second discrete element starts with C_0 @ D_1 = D_1
    np.testing.assert_allclose(S[2 * n], disc[0], atol=1e-15)


def test_n_continuous_override():
    model = _model(trimesh.creation.cylinder(0.02, 0.05), [_flip(0)], [(np.array([0, 0, 1.0]), np.zeros(3))])
    S = symmetry_transforms(model, n_continuous=64)
    assert S.shape == (128, 4, 4)
    np.testing.assert_allclose(S[1, :3, :3], so3_exp(np.array([0, 0, 2 * np.pi / 64])), atol=1e-15)
    with pytest.raises(InputError, match="n_continuous: expected a positive integer"):
        symmetry_transforms(model, n_continuous=0)
    with pytest.raises(InputError, match="max_sym_disc_step: expected a positive step"):
        symmetry_transforms(model, max_sym_disc_step=0.0)
