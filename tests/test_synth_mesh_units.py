"""``eprogdr synth --models MESH``: --mesh-units mm|m, a stated guess from the size when omitted,
and symmetries from a models_info.json beside the mesh or --symmetries."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from eprogdr.bop.models import guess_mesh_units, read_models, user_mesh_symmetries
from eprogdr.cli import app
from eprogdr.errors import InputError

runner = CliRunner()
SMALL = ["--scenes", "1", "--views", "2", "--width", "64", "--height", "48", "--seed", "0"]


def _synth(out, mesh, *extra):
    return runner.invoke(app, ["synth", str(out), "--models", str(mesh), *extra, *SMALL])


def _cylinder(path, scale):
    """A 60 x 60 x 100 mm cylinder, written in units of ``scale`` metres (0.001: millimetres)."""
    mesh = trimesh.creation.cylinder(radius=0.03 / scale, height=0.1 / scale, sections=24)
    mesh.export(path)
    return path


CONTINUOUS_Z = {"1": {"diameter": 116.6, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}


def test_guess_from_size(tmp_path):
    assert guess_mesh_units(_cylinder(tmp_path / "mm.ply", 0.001))[0] == "mm"
    assert guess_mesh_units(_cylinder(tmp_path / "m.ply", 1.0))[0] == "m"


def test_millimetre_mesh_is_guessed_and_said(tmp_path):
    mesh = _cylinder(tmp_path / "can.ply", 0.001)
    r = runner.invoke(app, ["synth", str(tmp_path / "ds"), "--models", str(mesh), *SMALL])
    assert r.exit_code == 0, r.output
    assert "read as millimetres" in r.output and "--mesh-units m" in r.output
    (model,) = read_models(tmp_path / "ds" / "models").values()
    assert model.diameter == pytest.approx(np.hypot(0.06, 0.1), rel=0.02)


def test_explicit_units_are_not_guessed(tmp_path):
    mesh = _cylinder(tmp_path / "can.ply", 0.001)
    r = _synth(tmp_path / "ds", mesh, "--mesh-units", "mm")
    assert r.exit_code == 0, r.output
    assert "mesh units" not in r.output
    r = _synth(tmp_path / "x", mesh, "--mesh-units", "km")
    assert r.exit_code == 2 and "--mesh-units" in r.output


def test_symmetries_beside_the_mesh_or_given(tmp_path):
    beside = tmp_path / "a"
    beside.mkdir()
    mesh = _cylinder(beside / "can.ply", 1.0)
    (beside / "models_info.json").write_text(json.dumps(CONTINUOUS_Z))
    r = runner.invoke(app, ["synth", str(tmp_path / "ds"), "--models", str(mesh), *SMALL])
    assert r.exit_code == 0, r.output
    assert "symmetries: from" in r.output
    (model,) = read_models(tmp_path / "ds" / "models").values()
    assert len(model.symmetries_continuous) == 1

    plain = _cylinder(tmp_path / "plain.ply", 1.0)
    sym = tmp_path / "sym.json"
    sym.write_text(json.dumps(CONTINUOUS_Z))
    r = _synth(tmp_path / "ds2", plain, "--symmetries", str(sym))
    assert r.exit_code == 0, r.output
    (model,) = read_models(tmp_path / "ds2" / "models").values()
    assert len(model.symmetries_continuous) == 1


def test_symmetries_file_errors(tmp_path):
    mesh = _cylinder(tmp_path / "can.ply", 1.0)
    with pytest.raises(InputError, match="symmetries file not found"):
        user_mesh_symmetries(mesh, 1, tmp_path / "nope.json")
    two = tmp_path / "two.json"
    two.write_text(json.dumps({"1": {"diameter": 1}, "2": {"diameter": 1}}))
    with pytest.raises(InputError, match="cannot tell which entry"):
        user_mesh_symmetries(mesh, 1, two)
