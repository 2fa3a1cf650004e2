"""Object models: write/read round trips in mm on disk and metres inside, models_info validation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial.distance import pdist

from eprogdr.bop import ObjectModel, compute_diameter, read_models, read_user_mesh, write_models
from eprogdr.errors import InputError
from eprogdr.geometry import make_pose, so3_exp


def _coloured_box() -> trimesh.Trimesh:
    box = trimesh.creation.box((0.1, 0.06, 0.04))
    box.visual.vertex_colors = np.array([[10 * i, 255 - 10 * i, 7, 255] for i in range(len(box.vertices))])
    return box


def _model(obj_id: int = 1) -> ObjectModel:
    mesh = _coloured_box()
    flip = make_pose(np.diag([-1.0, -1.0, 1.0]), [0.0, 0.0, 0.001])
    return ObjectModel(
        obj_id=obj_id,
        mesh=mesh,
        diameter=compute_diameter(mesh.vertices),
        bbox_min=np.array([-0.05, -0.03, -0.02]),
        bbox_size=np.array([0.1, 0.06, 0.04]),
        symmetries_discrete=flip[None],
    )


def _can(obj_id: int = 7) -> ObjectModel:
    """A cylinder about z, its continuous symmetry given with an unnormalised axis and an offset on it."""
    mesh = trimesh.creation.cylinder(radius=0.03, height=0.08, sections=32)
    lo, hi = mesh.bounds
    return ObjectModel(
        obj_id=obj_id,
        mesh=mesh,
        diameter=compute_diameter(mesh.vertices),
        bbox_min=lo,
        bbox_size=hi - lo,
        symmetries_discrete=np.zeros((0, 4, 4)),
        symmetries_continuous=((np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 0.001])),),
    )


@pytest.mark.parametrize("binary", [True, False])
def test_round_trip(tmp_path, binary):
    m = _model()
    write_models(tmp_path, [m, _can(7)], binary=binary)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "models_info.json",
        "obj_000001.ply",
        "obj_000007.ply",
    ]
    info = json.loads((tmp_path / "models_info.json").read_text())
    assert info["1"]["diameter"] == pytest.approx(m.diameter * 1000)  # mm on disk
    assert info["1"]["min_x"] == pytest.approx(-50.0) and info["1"]["size_y"] == pytest.approx(60.0)
    assert info["1"]["symmetries_discrete"][0][11] == pytest.approx(1.0)  # t_z in mm
    assert info["7"]["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 1.0]}]
    header = (tmp_path / "obj_000001.ply").read_bytes().split(b"end_header")[0].decode()
    for prop in ("x", "nx", "red", "green", "blue"):
        assert f"property {'uchar' if prop in ('red', 'green', 'blue') else 'float'} {prop}\n" in header

    back = read_models(tmp_path)
    assert sorted(back) == [1, 7]
    r = back[1]
    assert r.path == tmp_path / "obj_000001.ply"
    np.testing.assert_allclose(r.vertices, m.vertices, atol=1e-8)  # float32 mm
    np.testing.assert_array_equal(r.mesh.faces, m.mesh.faces)
    np.testing.assert_allclose(r.mesh.vertex_normals, m.mesh.vertex_normals, atol=1e-6)
    np.testing.assert_array_equal(r.mesh.visual.vertex_colors[:, :3], m.mesh.visual.vertex_colors[:, :3])
    assert r.diameter == pytest.approx(m.diameter, abs=1e-12)
    np.testing.assert_allclose(r.bbox_min, m.bbox_min, atol=1e-12)
    np.testing.assert_allclose(r.bbox_size, m.bbox_size, atol=1e-12)
    np.testing.assert_allclose(r.symmetries_discrete, m.symmetries_discrete, atol=1e-12)
    assert r.is_symmetric and not r.symmetries_continuous
    ((axis, offset),) = back[7].symmetries_continuous
    np.testing.assert_allclose(axis, [0, 0, 1])  # normalised
    np.testing.assert_allclose(offset, [0, 0, 0.001], atol=1e-15)


def test_write_is_deterministic(tmp_path):
    for d in ("a", "b"):
        write_models(tmp_path / d, [_model()])
    for name in ("models_info.json", "obj_000001.ply"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_textured_model_round_trip(tmp_path):
    sph = trimesh.creation.icosphere(subdivisions=1, radius=0.05)
    uv = np.c_[0.25 + 0.5 * (sph.vertices[:, 0] > 0), 0.25 + 0.5 * (sph.vertices[:, 2] > 0)]
    tex = Image.fromarray(np.random.default_rng(0).integers(0, 256, (8, 8, 3), dtype=np.uint8))
    sph.visual = trimesh.visual.TextureVisuals(uv=uv, image=tex)
    m = ObjectModel(3, sph, 0.1, np.full(3, -0.05), np.full(3, 0.1), np.zeros((0, 4, 4)))
    write_models(tmp_path, [m])
    header = (tmp_path / "obj_000003.ply").read_bytes().split(b"end_header")[0].decode()
    assert "comment TextureFile obj_000003.png" in header and "property float texture_u" in header
    r = read_models(tmp_path)[3]
    assert r.mesh.visual.kind == "texture"
    np.testing.assert_allclose(r.mesh.visual.uv, uv, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(r.mesh.visual.material.image.convert("RGB")), np.asarray(tex))
    assert not r.is_symmetric


def _info(tmp_path: Path, entry: dict) -> Path:
    write_models(tmp_path, [_model()])
    (tmp_path / "models_info.json").write_text(json.dumps({"1": entry}))
    return tmp_path


def _valid_entry() -> dict:
    return {
        "diameter": 123.0,
        "min_x": -50,
        "min_y": -30,
        "min_z": -20,
        "size_x": 100,
        "size_y": 60,
        "size_z": 40,
    }


def test_missing_diameter(tmp_path):
    e = _valid_entry()
    del e["diameter"]
    with pytest.raises(InputError, match=r"models_info\.json: diameter: obj_id 1: missing"):
        read_models(_info(tmp_path, e))


def test_bbox_fields_computed_when_absent(tmp_path):
    r = read_models(_info(tmp_path, {"diameter": 123.0}))[1]
    np.testing.assert_allclose(r.bbox_min, [-0.05, -0.03, -0.02], atol=1e-8)
    np.testing.assert_allclose(r.bbox_size, [0.1, 0.06, 0.04], atol=1e-8)


@pytest.mark.parametrize(
    "extra, pattern",
    [
        ({"diameter": "big"}, r"diameter: obj_id 1: expected a finite number"),
        ({"diameter": -3}, r"diameter: obj_id 1: expected a positive diameter"),
        ({"size_z": None, "min_z": [1]}, r"min_z: obj_id 1: expected a finite number"),
        (
            {"symmetries_discrete": [[1.0] * 15]},
            r"symmetries_discrete: obj_id 1, entry 0: expected 16 finite",
        ),
        (
            {"symmetries_discrete": [[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 2, 0, 0, 0, 0, 1]]},
            r"symmetries_discrete: obj_id 1, entry 0: not a rigid transform",
        ),
        (
            {"symmetries_discrete": [[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 1, 1]]},
            r"symmetries_discrete: obj_id 1, entry 0: not a rigid transform",
        ),
        (
            {"symmetries_continuous": [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]},
            r"symmetries_continuous.axis: obj_id 1, entry 0: the axis is zero",
        ),
        ({"symmetries_continuous": [{"axis": [0, 0, 1]}]}, r"symmetries_continuous: obj_id 1, entry 0"),
    ],
)
def test_bad_models_info(tmp_path, extra, pattern):
    e = {**_valid_entry(), **extra}
    with pytest.raises(InputError, match=r"models_info\.json: " + pattern):
        read_models(_info(tmp_path, e))


def test_missing_or_corrupt_mesh(tmp_path):
    _info(tmp_path, _valid_entry())
    (tmp_path / "obj_000001.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2")
    with pytest.raises(InputError, match=r"obj_000001\.ply: "):
        read_models(tmp_path)
    (tmp_path / "obj_000001.ply").unlink()
    with pytest.raises(InputError, match=r"obj_000001\.ply: model file not found"):
        read_models(tmp_path)
    with pytest.raises(InputError, match=r"models_info\.json: obj_id 4 is not listed"):
        read_models(tmp_path, obj_ids=[4])


def test_truncated_mesh_message_says_what_is_wrong(tmp_path):
    # trimesh reports a truncated binary PLY as a bare KeyError('list'); the message must still
    # say that the file is corrupt, not just "'list'".
    write_models(tmp_path, [_model()])
    ply = tmp_path / "obj_000001.ply"
    ply.write_bytes(ply.read_bytes()[:200])
    with pytest.raises(InputError, match=r"obj_000001\.ply: cannot load the mesh \(corrupt or unsupported"):
        read_models(tmp_path)


@pytest.mark.parametrize("suffix", ["ply", "obj", "glb"])
def test_load_user_mesh_units(tmp_path, suffix):
    box = _coloured_box()
    box.apply_scale(1000.0)  # the user's file is in mm
    path = tmp_path / f"user.{suffix}"
    box.export(path)
    flip = make_pose(np.diag([1.0, -1.0, -1.0]), np.zeros(3))
    m = read_user_mesh(path, 5, units="mm", symmetries_discrete=[flip])
    assert m.obj_id == 5 and m.path == path
    assert m.diameter == pytest.approx(np.sqrt(0.1**2 + 0.06**2 + 0.04**2), rel=1e-6)
    np.testing.assert_allclose(m.bbox_min, [-0.05, -0.03, -0.02], atol=1e-7)
    np.testing.assert_allclose(m.symmetries_discrete, flip[None])
    m_cm = read_user_mesh(path, 5, units="cm")
    assert m_cm.diameter == pytest.approx(10 * m.diameter, rel=1e-6)


def test_load_user_mesh_bad_arguments(tmp_path):
    path = tmp_path / "u.ply"
    _coloured_box().export(path)
    with pytest.raises(InputError, match="units: expected units 'm', 'cm' or 'mm'"):
        read_user_mesh(path, 1, units="inch")
    with pytest.raises(InputError, match="symmetries_discrete: entry 0 is not a rigid"):
        read_user_mesh(path, 1, symmetries_discrete=[np.diag([2.0, 1, 1, 1])])
    with pytest.raises(InputError, match="symmetries_continuous: entry 0"):
        read_user_mesh(path, 1, symmetries_continuous=[(np.zeros(3), np.zeros(3))])
    with pytest.raises(InputError, match=r"none\.obj: model file not found"):
        read_user_mesh(tmp_path / "none.obj", 1)


def test_compute_diameter_exact():
    rng = np.random.default_rng(0)
    for pts in (
        rng.normal(size=(500, 3)),
        rng.normal(size=(40, 3)),
        np.c_[rng.normal(size=(300, 2)), np.zeros(300)],
    ):
        assert compute_diameter(pts) == pytest.approx(pdist(pts).max(), rel=1e-12)
    assert compute_diameter(np.zeros((3, 3))) == 0.0


def test_scaled_rotated_model_keeps_normals(tmp_path):
    mesh = _coloured_box()
    mesh.apply_transform(make_pose(so3_exp(np.array([0.3, 0.2, -0.1])), np.zeros(3)))
    m = ObjectModel(
        2, mesh, compute_diameter(mesh.vertices), mesh.bounds[0], np.ptp(mesh.bounds, 0), np.zeros((0, 4, 4))
    )
    write_models(tmp_path, [m])
    r = read_models(tmp_path)[2]
    np.testing.assert_allclose(np.linalg.norm(r.mesh.vertex_normals, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(r.mesh.vertex_normals, mesh.vertex_normals, atol=1e-6)


def test_resample_for_evaluation_densifies_a_box_without_changing_it():
    from eprogdr.bop.models import resample_for_evaluation

    box = trimesh.creation.box(extents=(0.1, 0.06, 0.04))
    model = ObjectModel(
        obj_id=1,
        mesh=box,
        diameter=float(np.linalg.norm([0.1, 0.06, 0.04])),
        bbox_min=np.array([-0.05, -0.03, -0.02]),
        bbox_size=np.array([0.1, 0.06, 0.04]),
        symmetries_discrete=np.zeros((0, 4, 4)),
    )
    dense = resample_for_evaluation(model, max_edge_fraction=0.05)
    edges = dense.mesh.vertices[dense.mesh.edges_unique]
    assert np.linalg.norm(edges[:, 0] - edges[:, 1], axis=1).max() <= 0.05 * model.diameter + 1e-12
    assert len(dense.mesh.vertices) > 100
    np.testing.assert_allclose(dense.mesh.bounds, box.bounds)
    assert dense.mesh.is_watertight and np.isclose(dense.mesh.volume, box.volume)
    with pytest.raises(InputError, match="max_edge_fraction"):
        resample_for_evaluation(model, max_edge_fraction=0.0)


# ---------------------------------------------------------------------------------------------
# one reading of --models for every command (read_model_source)


def _box_ply(path: Path, scale: float = 1.0) -> Path:
    """A 120 x 80 x 45 mm box written in units of ``scale`` metres."""
    trimesh.creation.box((0.12 / scale, 0.08 / scale, 0.045 / scale)).export(path)
    return path


def test_read_model_source_takes_a_folder_or_a_mesh(tmp_path):
    from eprogdr.bop.models import read_model_source

    write_models(tmp_path / "models", [_model(1), _can(7)])
    src = read_model_source(tmp_path / "models")
    assert sorted(src.models) == [1, 7] and src.folder == tmp_path / "models" and src.mesh is None

    mesh = _box_ply(tmp_path / "my_box.ply", 0.001)  # in mm: guessed, and said
    src = read_model_source(mesh)
    (m,) = src.models.values()
    assert m.obj_id == 1 and src.folder is None and src.mesh == mesh and src.units == "mm"
    np.testing.assert_allclose(m.bbox_size, [0.12, 0.08, 0.045], atol=1e-9)
    assert src.notes[0].startswith("mesh units: my_box.ply is 120 units across: read as millimetres")
    # no symmetries declared: the shape's three flips are suggested (not used), with the JSON to declare
    assert not m.is_symmetric and src.suggested is not None and len(src.suggested.discrete) == 3
    assert (
        "symmetries: none declared for my_box.ply; its shape maps onto itself under 180° about x, "
        in src.notes[1]
    )
    entry = json.loads(src.notes[1].split("(or a --symmetries file): ")[1])
    (tmp_path / "models_info.json").write_text(json.dumps(entry))  # declared beside the mesh: used
    src = read_model_source(mesh, mesh_units="mm")
    assert len(src.models[1].symmetries_discrete) == 3 and src.notes == (
        f"symmetries: from {tmp_path / 'models_info.json'}",
    )


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: p / "nothing.ply", "nothing.ply: --models: no such models folder or mesh file"),
        (
            lambda p: (p / "empty").mkdir() or p / "empty",
            "empty: --models: a models folder needs models_info.json",
        ),
    ],
)
def test_read_model_source_refusals(tmp_path, make, message):
    from eprogdr.bop.models import read_model_source

    with pytest.raises(InputError, match=message):
        read_model_source(make(tmp_path))


def test_a_declared_symmetry_that_the_mesh_lacks_is_refused(tmp_path):
    from eprogdr.bop.models import read_model_source

    mesh = _box_ply(tmp_path / "my_box.ply")
    quarter = make_pose(so3_exp(np.array([np.pi / 2, 0.0, 0.0])), np.zeros(3))  # about the long axis
    (tmp_path / "models_info.json").write_text(
        json.dumps({"1": {"symmetries_discrete": [quarter.reshape(16).tolist()]}})
    )
    with pytest.raises(InputError) as e:
        read_model_source(mesh, mesh_units="m")
    assert str(e.value).startswith(
        f"{tmp_path / 'models_info.json'}: symmetries_discrete: obj_id 1, entry 0 (90° about x) does not map "
        "the mesh onto itself: it moves the surface "
    )


def test_sceneopt_run_and_synth_read_a_mesh_the_same_way(tmp_path):
    from eprogdr.synth.config import SynthConfig
    from eprogdr.synth.object_set import load_object_set
    from sceneopt.runner import resolve_models

    mesh = _box_ply(tmp_path / "my_box.ply")
    notes: list[str] = []
    models, folder = resolve_models(mesh, notes=notes)  # refused before: "expected a BOP models folder"
    assert folder is None and sorted(models) == [1]
    assert notes[0].startswith("mesh units: my_box.ply is 0.12 units across: read as metres")
    (synth,) = load_object_set(SynthConfig(models_path=mesh, mesh_units="m"))
    np.testing.assert_array_equal(models[1].mesh.vertices, synth.mesh.vertices)
    assert models[1].diameter == synth.diameter and models[1].path == synth.path == mesh
    # and a BOP models folder in both
    write_models(tmp_path / "models", [_model(1), _can(7)])
    models, folder = resolve_models(str(tmp_path / "models"))
    assert folder == tmp_path / "models" and sorted(models) == [1, 7]
    assert [m.obj_id for m in load_object_set(SynthConfig(models_path=tmp_path / "models"))] == [1, 7]
    with pytest.raises(InputError, match="--models: no such models folder or mesh file"):
        resolve_models(tmp_path / "none.ply")
