"""The one closed set of method names and its check."""

from __future__ import annotations

import pytest

from eprogdr.errors import InputError
from sceneopt.methods import INCREMENTAL_METHODS, METHODS, MIXTURE_METHODS, check_method


def test_the_sets_nest_and_the_check_names_what_is_allowed():
    assert METHODS == ("max-sum", "max", "hybrid", "robust-gaussian")
    assert set(MIXTURE_METHODS) <= set(INCREMENTAL_METHODS) <= set(METHODS)
    assert "hybrid" not in INCREMENTAL_METHODS
    for m in METHODS:
        assert check_method(m) == m
    with pytest.raises(InputError, match=r"--method: expected one of \['max-sum', 'max'\], got 'hybrid'"):
        check_method("hybrid", MIXTURE_METHODS, field="--method")
    with pytest.raises(InputError, match="got None"):
        check_method(None)


def test_the_cli_and_the_pipeline_take_their_names_from_the_one_set():
    from typer.testing import CliRunner

    from sceneopt.cli import app
    from sceneopt.pipeline import optimize_scenes

    help_text = CliRunner().invoke(app, ["optimize", "--help"], env={"COLUMNS": "200"}).output
    assert " | ".join(METHODS) in help_text
    with pytest.raises(InputError, match="method: expected one of"):
        optimize_scenes([], [], method="max-product")
