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


# ---------------------------------------------------------------------------------------------
# symmetries found on the surface (suggest_symmetries) and declared ones checked (check_symmetries)


def _rot(axis: str, deg: float) -> np.ndarray:
    w = np.zeros(3)
    w["xyz".index(axis)] = math.radians(deg)
    return make_pose(so3_exp(w), np.zeros(3))


def _same_set(a: np.ndarray, b: np.ndarray) -> bool:
    """The same rotations, in any order."""
    if len(a) != len(b):
        return False
    return all(min(rotation_error(x[:3, :3].T @ y[:3, :3]) for y in b) < 1e-6 for x in a)


def test_shipped_demo_symmetries_pass_the_check_and_are_the_suggested_ones(tmp_path):
    import time

    from eprogdr.bop.models import read_models, write_models
    from eprogdr.bop.symmetry_search import check_symmetries, suggest_symmetries
    from eprogdr.synth.objects import DEMO_OBJECT_NAMES, demo_objects

    objects = demo_objects()
    for m in objects:
        check_symmetries(m)  # every declared symmetry maps the mesh onto itself
        t0 = time.perf_counter()
        s = suggest_symmetries(m)
        assert time.perf_counter() - t0 < 5.0  # fast: a few thousand samples, a KD-tree
        name = DEMO_OBJECT_NAMES[m.obj_id]
        assert _same_set(s.discrete, m.symmetries_discrete), (name, s.describe())
        assert len(s.continuous) == len(m.symmetries_continuous), (name, s.describe())
        for (a, o), (b, p) in zip(s.continuous, m.symmetries_continuous, strict=True):
            assert abs(float(np.dot(a, b))) == pytest.approx(1.0) and np.allclose(o, p, atol=1e-6)
    box = next(m for m in objects if DEMO_OBJECT_NAMES[m.obj_id] == "box")
    assert suggest_symmetries(box).describe() == ["180° about x", "180° about y", "180° about z"]
    # written as a BOP models folder and read back, they pass the check of read_models too
    write_models(tmp_path, objects)
    assert sorted(read_models(tmp_path)) == [m.obj_id for m in objects]


def test_a_wrong_declared_symmetry_is_refused_with_the_object_and_the_distance(tmp_path):
    import dataclasses
    import json

    from eprogdr.bop.models import read_models, write_models
    from eprogdr.bop.symmetry_search import check_symmetries
    from eprogdr.synth.objects import demo_object

    box = demo_object(3)  # 120 x 80 x 45 mm: a quarter turn about its long axis (x) is no symmetry
    wrong = dataclasses.replace(box, symmetries_discrete=np.stack([_rot("x", 180), _rot("x", 90)]))
    with pytest.raises(InputError) as e:
        check_symmetries(wrong)
    msg = str(e.value)
    assert msg.startswith("symmetries_discrete: obj_id 3, entry 1 (90° about x) does not map the mesh onto")
    moved = float(msg.split("it moves the surface ")[1].split(" mm")[0])
    assert 4.0 < moved < 15.0 and "% of the diameter 151.1 mm; at most 1% is accepted" in msg

    # from a models_info.json: the file and the field are named
    write_models(tmp_path, [box])
    info = json.loads((tmp_path / "models_info.json").read_text())
    info["3"]["symmetries_continuous"] = [{"axis": [1, 0, 0], "offset": [0, 0, 0]}]
    (tmp_path / "models_info.json").write_text(json.dumps(info))
    with pytest.raises(InputError) as e:
        read_models(tmp_path)
    assert str(e.value).startswith(
        f"{tmp_path / 'models_info.json'}: symmetries_continuous: obj_id 3, entry 0 (continuous about x, "
        "tested at "
    )
    # a symmetry about a line off the object's axis is refused too (the bottle about x = 30 mm)
    bottle = demo_object(5)
    off = dataclasses.replace(
        bottle, symmetries_continuous=((np.array([0.0, 0, 1]), np.array([0.03, 0, 0])),)
    )
    with pytest.raises(InputError, match=r"obj_id 5, entry 0 \(continuous about z"):
        check_symmetries(off)


def test_suggestions_of_simple_shapes():
    from eprogdr.bop.symmetry_search import suggest_symmetries

    cube = suggest_symmetries(trimesh.creation.box((0.1, 0.1, 0.1)))
    assert len(cube.discrete) == 23 and not cube.continuous  # the cube's rotation group
    square = suggest_symmetries(trimesh.creation.box((0.1, 0.1, 0.03)))
    assert len(square.discrete) == 7 and "90° about z" in square.describe()  # 8 rotations of a square
    can = suggest_symmetries(trimesh.creation.cylinder(radius=0.03, height=0.08, sections=24))
    assert can.describe() == ["180° about x", "continuous about z"]  # a flip, composed with the turns
    assert can.models_info_fields() == {
        "symmetries_discrete": [
            [1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        ],
        "symmetries_continuous": [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}],
    }
    cone = suggest_symmetries(trimesh.creation.cone(0.03, 0.1, sections=48))
    assert cone.describe() == ["continuous about z"]
    # off the origin and turned: found about the surface's own axes, through its centre
    T = make_pose(so3_exp(np.array([0.3, 0.5, -0.2])), np.array([0.01, 0.02, 0.0]))
    box = trimesh.creation.box((0.12, 0.08, 0.045), transform=T)
    s = suggest_symmetries(box)
    assert len(s.discrete) == 3
    tree = cKDTree(box.vertices)
    for S in s.discrete:  # each maps the box's corners onto its corners
        d, _ = tree.query(transform_points(S, box.vertices))
        assert d.max() < 1e-9
    asym = trimesh.util.concatenate(
        [trimesh.creation.box((0.1, 0.06, 0.04)), trimesh.creation.box((0.02, 0.02, 0.02), transform=T)]
    )
    assert not suggest_symmetries(asym).found


def test_a_symmetry_of_a_mesh_without_surface_is_refused():
    from eprogdr.bop.symmetry_search import check_symmetries

    points = trimesh.Trimesh(
        vertices=np.random.default_rng(0).normal(size=(10, 3)) * 0.05, faces=np.zeros((0, 3))
    )
    model = ObjectModel(1, points, 0.1, np.zeros(3), np.ones(3), _flip(2)[None], ())
    with pytest.raises(
        InputError, match=r"symmetries_discrete: obj_id 1: the mesh has no surface .*cannot have"
    ):
        check_symmetries(model)
