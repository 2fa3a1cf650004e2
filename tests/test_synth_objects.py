"""The built-in demo objects: ids, sizes, frames, exact symmetry annotations, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from eprogdr.errors import InputError
from eprogdr.geometry import make_pose, so3_exp
from eprogdr.render import RenderInstance, render_scene
from eprogdr.synth.objects import DEMO_OBJECT_NAMES, demo_object, demo_objects


@pytest.fixture(scope="module")
def objects():
    return {o.obj_id: o for o in demo_objects()}


def _rot(axis: str, angle: float) -> np.ndarray:
    vec = {"x": [1.0, 0.0, 0.0], "y": [0.0, 1.0, 0.0], "z": [0.0, 0.0, 1.0]}[axis]
    return trimesh.transformations.rotation_matrix(angle, vec)


def _apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


def _surface_distance(mesh: trimesh.Trimesh, pts: np.ndarray) -> np.ndarray:
    """Exact distance of each point to the mesh surface (trimesh.proximity needs rtree, which is
    not installed). A triangle f is at least |p - c_f| - r_max away (c_f: centroid, r_max: largest
    centroid-to-vertex distance), so only triangles within d0 + r_max of p can be nearer than the
    triangle of the nearest centroid (at distance d0): those are all checked exactly."""
    tris = mesh.triangles
    centroid = tris.mean(axis=1)
    r_max = np.linalg.norm(tris - centroid[:, None], axis=2).max()
    tree = cKDTree(centroid)
    _, nearest = tree.query(pts)
    d0 = np.linalg.norm(trimesh.triangles.closest_point(tris[nearest], pts) - pts, axis=1)
    candidates = tree.query_ball_point(pts, r=d0 + r_max + 1e-12)
    owner = np.repeat(np.arange(len(pts)), [len(c) for c in candidates])
    faces = np.concatenate([np.asarray(c, dtype=np.int64) for c in candidates])
    dist = np.linalg.norm(trimesh.triangles.closest_point(tris[faces], pts[owner]) - pts[owner], axis=1)
    out = np.full(len(pts), np.inf)
    np.minimum.at(out, owner, dist)
    return out


def _subsample(pts: np.ndarray, n: int = 400) -> np.ndarray:
    if len(pts) <= n:
        return pts
    return pts[np.random.default_rng(0).choice(len(pts), n, replace=False)]


def test_ids_names_and_order(objects):
    assert sorted(objects) == [1, 2, 3, 4, 5, 6]
    assert set(DEMO_OBJECT_NAMES) == set(objects)
    assert len(set(DEMO_OBJECT_NAMES.values())) == 6
    assert [o.obj_id for o in demo_objects()] == [1, 2, 3, 4, 5, 6]


def test_unknown_id_names_the_argument():
    with pytest.raises(InputError, match="obj_id.*unknown demo object id 7"):
        demo_object(7)


def test_sizes_frames_and_meshes(objects):
    for obj in objects.values():
        mesh = obj.mesh
        assert 0.05 <= obj.diameter <= 0.20, obj.obj_id
        assert obj.bbox_size.max() <= 0.20
        # BOP model frame: origin at the centre of the 3D bounding box.
        np.testing.assert_allclose(obj.bbox_min + obj.bbox_size / 2, 0.0, atol=1e-12)
        np.testing.assert_allclose(obj.bbox_min, mesh.bounds[0], atol=0)
        assert mesh.is_watertight, obj.obj_id
        assert mesh.volume > 0, obj.obj_id
        assert mesh.visual.kind == "vertex", obj.obj_id
        assert obj.symmetries_discrete.shape[1:] == (4, 4)


def test_diameter_is_max_vertex_distance(objects):
    for obj in objects.values():
        v = obj.vertices
        if len(v) <= 3000:
            d = np.sqrt(((v[:, None] - v[None]) ** 2).sum(-1)).max()
            assert obj.diameter == pytest.approx(d, rel=1e-12)
        else:
            sub = v[np.random.default_rng(0).choice(len(v), 2000, replace=False)]
            lower = np.sqrt(((sub[:, None] - sub[None]) ** 2).sum(-1)).max()
            assert lower <= obj.diameter + 1e-12
            assert obj.diameter <= np.linalg.norm(obj.bbox_size) + 1e-12


def test_colours(objects):
    grey = np.unique(objects[2].mesh.visual.vertex_colors, axis=0)
    assert len(grey) == 1, "texture-less object must have a single colour"
    assert len(np.unique(objects[1].mesh.visual.vertex_colors, axis=0)) >= 8, (
        "textured object needs a pattern"
    )


def test_annotations_per_object(objects):
    assert objects[1].symmetries_discrete.shape[0] == 0 and not objects[1].symmetries_continuous
    assert objects[2].symmetries_discrete.shape[0] == 0 and not objects[2].symmetries_continuous
    assert objects[3].symmetries_discrete.shape[0] == 3
    assert objects[4].symmetries_discrete.shape[0] == 3
    assert objects[5].symmetries_discrete.shape[0] == 0 and len(objects[5].symmetries_continuous) == 1
    axis, offset = objects[5].symmetries_continuous[0]
    np.testing.assert_allclose(axis, [0, 0, 1])
    np.testing.assert_allclose(offset, [0, 0, 0])
    assert not objects[6].is_symmetric


def test_discrete_symmetries_map_mesh_and_colours_onto_themselves(objects):
    for obj in objects.values():
        v = obj.vertices
        colours = obj.mesh.visual.vertex_colors
        tree = cKDTree(v)
        for S in obj.symmetries_discrete:
            np.testing.assert_allclose(S[:3, :3] @ S[:3, :3].T, np.eye(3), atol=1e-12)
            assert np.linalg.det(S[:3, :3]) == pytest.approx(1.0)
            assert not np.allclose(S, np.eye(4)), "identity must not be listed"
            dist, idx = tree.query(_apply(S, v))
            assert dist.max() < 1e-9 * obj.diameter, (obj.obj_id, dist.max())
            np.testing.assert_array_equal(colours[idx], colours)


def test_surface_distance_helper_is_exact():
    box = trimesh.creation.box((0.1, 0.2, 0.3))
    pts = np.array([[0.0, 0.0, 0.2], [0.09, 0.0, 0.0], [0.0, 0.0, 0.0], [0.06, 0.11, 0.0]])
    np.testing.assert_allclose(
        _surface_distance(box, pts), [0.05, 0.04, 0.05, np.hypot(0.01, 0.01)], atol=1e-12
    )


def test_continuous_symmetry_maps_surface_onto_itself(objects):
    obj = objects[5]
    ((axis, offset),) = obj.symmetries_continuous
    v = obj.vertices
    colours = obj.mesh.visual.vertex_colors
    for angle in (0.3, 1.1, 2.0, 4.0):
        T = trimesh.transformations.rotation_matrix(angle, axis, point=offset)
        moved = _apply(T, v)
        # The 64-gon is within its sagitta (< 0.05 mm) of the ideal surface of revolution.
        assert _surface_distance(obj.mesh, moved).max() < 5e-4 * obj.diameter
        # Colours depend on height only.
        _, idx = cKDTree(v).query(moved)
        same_height = np.abs(v[idx, 2] - moved[:, 2]) < 1e-9
        np.testing.assert_array_equal(colours[idx][same_height], colours[same_height])


@pytest.mark.parametrize(
    ("obj_id", "candidates"),
    [
        (1, ["x180", "y180", "z180", "z90"]),
        (2, ["x180", "y180", "z180", "z90"]),
        (3, ["z90", "x90"]),
        (4, ["x180", "y180", "z45"]),
        (5, ["x180", "y180"]),
        (6, ["x180", "y180", "z180", "z90"]),
    ],
)
def test_unannotated_transforms_are_not_symmetries(objects, obj_id, candidates):
    table = {
        "x180": _rot("x", np.pi),
        "y180": _rot("y", np.pi),
        "z180": _rot("z", np.pi),
        "z90": _rot("z", np.pi / 2),
        "x90": _rot("x", np.pi / 2),
        "z45": _rot("z", np.pi / 4),
    }
    obj = objects[obj_id]
    for name in candidates:
        moved = _apply(table[name], _subsample(obj.vertices))
        assert _surface_distance(obj.mesh, moved).max() > 0.02 * obj.diameter, (obj_id, name)


def test_mug_handle_hides_behind_body(objects):
    """From -x the silhouette is the body's width (8 cm); from +y the handle widens it (10.8 cm)."""
    mug = objects[6]
    f, dist, w, h = 400.0, 0.5, 160, 120
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])

    def width_from(R_cam_obj: np.ndarray) -> float:
        T = make_pose(R_cam_obj, np.array([0.0, 0.0, dist]))
        mask = render_scene([RenderInstance(mug.mesh, T, 1)], K, w, h).amodal_masks[0]
        cols = np.nonzero(mask.any(axis=0))[0]
        return (cols.max() - cols.min() + 1) * dist / f

    # Rows are the camera axes in object coordinates (x right, y down = object -z, z forward).
    R_from_minus_x = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    R_from_plus_y = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]])
    assert np.linalg.det(R_from_minus_x) == pytest.approx(1) and np.linalg.det(
        R_from_plus_y
    ) == pytest.approx(1)
    # The near side of the body is at depth dist - r, so its silhouette is slightly wider than 8 cm.
    assert width_from(R_from_minus_x) == pytest.approx(0.08, abs=0.01)
    assert width_from(R_from_plus_y) == pytest.approx(0.108, abs=0.01)
    # A small rotation about the axis keeps the handle hidden: one view cannot tell the rotation.
    assert width_from(R_from_minus_x @ so3_exp(np.array([0, 0, 0.2]))) == pytest.approx(0.08, abs=0.01)


def test_determinism():
    a = demo_objects()
    b = demo_objects()
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.mesh.vertices, y.mesh.vertices)
        np.testing.assert_array_equal(x.mesh.faces, y.mesh.faces)
        np.testing.assert_array_equal(x.mesh.visual.vertex_colors, y.mesh.visual.vertex_colors)
        np.testing.assert_array_equal(x.symmetries_discrete, y.symmetries_discrete)
        assert x.diameter == y.diameter
