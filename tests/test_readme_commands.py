"""The README's command-line block runs as written, in order, in an empty folder.

Two commands need something the block does not make: ``eprogdr eval --results results.csv`` gets
the ground truth as results (``eprogdr gt-results``), and ``sceneopt view`` (a window) is run with
``--help`` only; ``tests/test_sceneopt_cli_view.py`` covers the viewer itself. Slow: it renders
the README's full datasets (15 test images and 200 train_pbr images at 640x480).
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"## Command line\s+```bash\n(.*?)```", text, re.S).group(1)
    joined = block.replace("\\\n", " ")
    return [line.strip() for line in joined.splitlines() if line.strip() and not line.startswith("#")]


def test_the_block_is_found():
    cmds = readme_commands()
    assert [c.split()[:2] for c in cmds] == [
        ["eprogdr", "synth"],
        ["eprogdr", "synth"],
        ["eprogdr", "eval"],
        ["sceneopt", "simulate"],
        ["sceneopt", "optimize"],
        ["eprogdr", "train"],
        ["eprogdr", "train"],
        ["eprogdr", "export"],
        ["eprogdr", "calibrate"],
        ["eprogdr", "predict"],
        ["sceneopt", "run"],
        ["sceneopt", "live"],
        ["sceneopt", "next-view"],
        ["sceneopt", "view"],
    ]


@pytest.mark.slow
def test_readme_commands_run_as_written(tmp_path):
    shutil.copytree(ROOT / "configs", tmp_path / "configs")  # the block runs from the checkout's root
    for cmd in readme_commands():
        argv = shlex.split(cmd)
        if argv[:2] == ["eprogdr", "eval"]:
            pre = ["gt-results", "--dataset", "OUT", "--split", "test", "--out", "results.csv"]
            subprocess.run([str(BIN / "eprogdr"), *pre], cwd=tmp_path, check=True, capture_output=True)
        if argv[:2] == ["sceneopt", "view"]:
            argv = [*argv, "--help"]
        argv[0] = str(BIN / argv[0])
        r = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, f"{cmd}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    assert (tmp_path / "fused" / "scene.json").is_file() and (tmp_path / "scores.json").is_file()
    assert (tmp_path / "scene" / "sceneopt_run.json").is_file()
    assert (tmp_path / "live" / "scene.rrd").is_file() and (tmp_path / "live" / "next_views.rrd").is_file()
    assert (tmp_path / "model.pt").is_file() and (tmp_path / "dists.npz").is_file()
