"""``eprogdr synth`` and SynthConfig files: options, YAML/JSON settings and error messages."""

from __future__ import annotations

import json

import pytest
import typer
from typer.testing import CliRunner

from eprogdr.bop.dataset import BopDataset
from eprogdr.errors import InputError
from eprogdr.synth import SynthConfig, load_config
from eprogdr.synth.cli import synth_command

app = typer.Typer()
app.command()(synth_command)
runner = CliRunner()

TINY = ["--width", "64", "--height", "48", "--objects", "3,6", "--seed", "1"]


def _flat(text: str) -> str:
    return " ".join(text.split())


def test_cli_writes_a_multiview_test_split(tmp_path):
    out = tmp_path / "ds"
    res = runner.invoke(app, [str(out), "--split", "test", "--scenes", "1", "--views", "2", *TINY])
    assert res.exit_code == 0, res.output
    assert "wrote 1 scene(s) (" in _flat(res.output)
    assert "kept" not in res.output  # a fresh folder: nothing about kept scenes (not "kept 0")
    ds = BopDataset(out)
    assert ds.scene_ids("test") == [0]
    assert sorted(ds.scene("test", 0).images) == [0, 1]
    assert ds.image_size(ds.image("test", 0, 0)) == (64, 48)
    assert {g.obj_id for g in ds.image("test", 0, 0).gt} <= {3, 6}
    # running it again keeps the complete scene
    res = runner.invoke(app, [str(out), "--split", "test", "--scenes", "1", "--views", "2", *TINY])
    assert res.exit_code == 0 and "wrote 0 scene(s), kept 1 complete one(s)" in _flat(res.output)


def test_cli_train_pbr_split(tmp_path):
    out = tmp_path / "pbr"
    res = runner.invoke(
        app, [str(out), "--split", "train_pbr", "--scenes", "1", "--images-per-scene", "2", *TINY]
    )
    assert res.exit_code == 0, res.output
    assert len(list((out / "train_pbr" / "000000" / "rgb").glob("*.jpg"))) == 2


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--objects", "1,x"], "--objects"),
        (["--objects", "1,42"], "unknown demo object id"),
        (["--split", "val"], "split"),
        (["--scenes", "-1"], "n_scenes"),
        (["--width", "4"], "image size"),
        (["--models", "/nonexistent/mesh.ply"], "/nonexistent/mesh.ply"),
    ],
)
def test_cli_bad_input_exits_2_with_a_message(tmp_path, args, expected):
    res = runner.invoke(app, [str(tmp_path / "ds"), *args])
    assert res.exit_code == 2
    assert "error:" in res.output and expected in _flat(res.output)


def test_cli_reads_a_config_file_and_options_override_it(tmp_path):
    cfg = tmp_path / "synth.yaml"
    cfg.write_text(
        "split: train_pbr\nn_scenes: 1\nimages_per_scene: 1\nwidth: 48\nheight: 40\nobject_ids: [5]\n"
    )
    out = tmp_path / "ds"
    res = runner.invoke(app, [str(out), "--config", str(cfg), "--width", "56"])
    assert res.exit_code == 0, res.output
    ds = BopDataset(out)
    assert ds.splits() == ["train_pbr"]
    assert ds.image_size(ds.image("train_pbr", 0, 0)) == (56, 40)


def test_load_config_yaml_and_json(tmp_path):
    y = tmp_path / "a.yml"
    y.write_text("views: 4\nobjects_per_scene: [2, 3]\nmodels_path: models\n")
    c = load_config(y)
    assert c.views == 4 and c.objects_per_scene == (2, 3) and c.models_path == tmp_path / "models"
    j = tmp_path / "a.json"
    j.write_text(json.dumps({"split": "train_pbr", "seed": 7, "object_ids": [1, 2]}))
    c = load_config(j)
    assert (c.split, c.seed, c.object_ids) == ("train_pbr", 7, (1, 2))


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("viewz: 3\n", "viewz"),
        ("views: 0\n", "views"),
        ("objects_per_scene: 5\n", "objects_per_scene"),
        ("noise_std: [3, 1]\n", "noise_std"),
        ("object_ids: [1, 1]\n", "object_ids"),
        ("depth_scale: -1\n", "depth_scale"),
        ("seed: 1.5\n", "seed"),
    ],
)
def test_bad_config_file_names_the_file_and_field(tmp_path, text, field):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(InputError) as e:
        load_config(p)
    assert e.value.field == field
    assert str(p) in str(e.value)


def test_malformed_or_missing_config_file(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(InputError, match="malformed"):
        load_config(p)
    with pytest.raises(InputError, match="not found"):
        load_config(tmp_path / "missing.yaml")


def test_fingerprint_ignores_scene_count_and_workers():
    a = SynthConfig(n_scenes=1, workers=1)
    assert a.fingerprint("m") == SynthConfig(n_scenes=5, workers=2).fingerprint("m")
    assert a.fingerprint("m") != SynthConfig(seed=1).fingerprint("m")
    assert a.fingerprint("m") != a.fingerprint("other models")


def test_cli_unwritable_output_is_an_error_message_not_a_traceback(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder\n")
    res = runner.invoke(app, [str(blocker / "ds"), "--split", "test", "--scenes", "1", "--views", "2", *TINY])
    assert res.exit_code == 2, res.output
    assert "error:" in res.output and "cannot write" in _flat(res.output) and "a_file" in _flat(res.output)
    assert res.exception is None or isinstance(res.exception, SystemExit)


def test_cli_mesh_of_ones_own_suggests_its_symmetries_and_refuses_a_wrong_one(tmp_path):
    import trimesh

    mesh = tmp_path / "my_box.ply"
    trimesh.creation.box((0.12, 0.08, 0.045)).export(mesh)
    small = ["--scenes", "1", "--views", "2", "--width", "48", "--height", "36", "--mesh-units", "m"]
    res = runner.invoke(app, [str(tmp_path / "ds"), "--models", str(mesh), *small])
    assert res.exit_code == 0, res.output
    flat = _flat(res.output)
    assert "symmetries: none declared for my_box.ply; its shape maps onto itself under 180° about x, " in flat
    assert '{"1": {"symmetries_discrete": [[1.0, 0.0, 0.0, 0.0, 0.0, -1.0,' in flat
    # a quarter turn about the long axis, declared beside the mesh: refused in one line, nothing written
    quarter = [1, 0, 0, 0, 0, 0, -1, 0, 0, 1, 0, 0, 0, 0, 0, 1]
    (tmp_path / "models_info.json").write_text(json.dumps({"1": {"symmetries_discrete": [quarter]}}))
    res = runner.invoke(app, [str(tmp_path / "ds2"), "--models", str(mesh), *small])
    assert res.exit_code == 2
    assert (
        "models_info.json: symmetries_discrete: obj_id 1, entry 0 (90° about x) does not map the mesh onto "
        "itself: it moves the surface"
    ) in _flat(res.output)
    assert not (tmp_path / "ds2").exists()
