"""One spelling per concept across the ``eprogdr`` and ``sceneopt`` commands, ``--version``, flags
without a value metavar, and the old spellings still taken for one release with a note."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from eprogdr.cli import app as eprogdr_app
from sceneopt.cli import app as sceneopt_app

runner = CliRunner()
APPS = {"eprogdr": eprogdr_app, "sceneopt": sceneopt_app}


def _commands():
    for name, app in APPS.items():
        group = typer.main.get_command(app)
        for cmd_name, cmd in group.commands.items():
            yield name, cmd_name, cmd


def _visible_options(cmd) -> set[str]:
    # typer vendors click (typer._click): options are the parameters that are not arguments.
    return {o for p in cmd.params if p.param_type_name == "option" and not p.hidden for o in p.opts}


@pytest.mark.parametrize("name", sorted(APPS))
def test_version(name):
    r = runner.invoke(APPS[name], ["--version"])
    assert r.exit_code == 0 and r.output.strip() == f"{name} 0.1.0"


def test_one_spelling_per_concept():
    seen = {(app, cmd): _visible_options(c) for app, cmd, c in _commands()}
    everywhere = set().union(*seen.values())
    # Samples are --samples, ground-truth boxes --gt-boxes, the networks --estimator / --detector.
    assert "--num-samples" not in everywhere
    assert {"--samples", "--gt-boxes"} <= seen[("eprogdr", "predict")]
    assert "--gt-boxes" in seen[("sceneopt", "run")] and "--gt-boxes" in seen[("sceneopt", "demo")]
    assert "--estimator" in seen[("eprogdr", "predict")] and "--detector" in seen[("eprogdr", "detect")]
    checkpoint = sorted(k for k, v in seen.items() if "--checkpoint" in v)
    assert checkpoint == [("eprogdr", "export")]  # the one command that takes either kind
    # --cameras auto wherever cameras are chosen; depth on by default in the estimating commands.
    for key in (("sceneopt", "run"), ("sceneopt", "optimize")):
        cmd = dict(((a, c), x) for a, c, x in _commands())[key]
        cams = next(p for p in cmd.params if "--cameras" in getattr(p, "opts", ()))
        assert cams.default == "auto", key
    for key in (("sceneopt", "run"), ("eprogdr", "predict"), ("eprogdr", "calibrate")):
        cmd = dict(((a, c), x) for a, c, x in _commands())[key]
        assert next(p for p in cmd.params if p.name == "depth").default is True, key


@pytest.mark.parametrize("app_cmd", [f"{a} {c}" for a, c, _ in _commands()])
def test_flags_show_no_value_metavar(app_cmd):
    app, cmd = app_cmd.split()
    r = runner.invoke(APPS[app], [cmd, "--help"], terminal_width=200)
    assert r.exit_code == 0, r.output
    bad = [ln for ln in r.output.splitlines() if "<bool>" in ln and "--help" not in ln]
    assert not bad, bad


def test_old_spellings_work_with_a_note(tiny_multiview_dataset, tiny_checkpoints, tmp_path):
    args = [
        "predict",
        "--dataset",
        str(tiny_multiview_dataset),
        "--checkpoint",
        str(tiny_checkpoints["phase2"]),
    ]
    args += ["--detections", "gt", "--num-samples", "8", "--out", str(tmp_path / "d.npz")]
    r = runner.invoke(eprogdr_app, args)
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    for old, new in (
        ("--checkpoint", "--estimator"),
        ("--detections gt", "--gt-boxes"),
        ("--num-samples", "--samples"),
    ):
        assert f"note: {old} is deprecated, use {new}" in text
    assert (tmp_path / "d.npz").is_file()
    both = [
        "predict",
        "--dataset",
        str(tiny_multiview_dataset),
        "--estimator",
        "demo",
        "--checkpoint",
        "demo",
    ]
    r = runner.invoke(eprogdr_app, [*both, "--out", str(tmp_path / "e.npz")])
    assert r.exit_code == 2 and "--checkpoint is its old spelling" in " ".join(r.output.split())
