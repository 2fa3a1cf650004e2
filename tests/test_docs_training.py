"""docs/training.md's command block (mesh -> synthetic data -> detector and estimator -> scene) runs as
written, with the tiny configurations and sizes in place of the real ones."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import trimesh

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
# What makes the block fast: tiny networks, a few small images. Everything else runs as written.
TINY = {
    "configs/demo.yaml": str(ROOT / "configs" / "tiny.yaml"),
    "configs/demo_detector.yaml": str(ROOT / "configs" / "detector_tiny.yaml"),
    "--scenes 40": "--scenes 3",
    "--images-per-scene 25": "--images-per-scene 3 --width 160 --height 120",
    "--views 5": "--views 3 --width 160 --height 120",
}


def training_commands() -> list[str]:
    text = (ROOT / "docs" / "training.md").read_text()
    block = re.search(r"```bash\n(.*?)```", text, re.S).group(1)
    lines = [ln.strip() for ln in block.replace("\\\n", " ").splitlines()]
    return [ln for ln in lines if ln and not ln.startswith("#")]


def test_the_block_is_the_whole_chain():
    assert [c.split()[:2] for c in training_commands()] == [
        ["eprogdr", "synth"],
        ["eprogdr", "synth"],
        ["eprogdr", "train-detector"],
        ["eprogdr", "train"],
        ["eprogdr", "train"],
        ["eprogdr", "calibrate"],
        ["sceneopt", "run"],
    ]


@pytest.mark.slow
def test_training_block_runs(tmp_path):
    trimesh.creation.box(extents=(60.0, 40.0, 20.0)).export(tmp_path / "my_part.ply")
    for cmd in training_commands():
        for a, b in TINY.items():
            cmd = cmd.replace(a, b)
        argv = shlex.split(cmd)
        argv[0] = str(BIN / argv[0])
        if argv[1] == "run":
            argv += ["--samples", "16", "--min-views", "1"]
        r = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, f"{cmd}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    assert (tmp_path / "scene" / "sceneopt_run.json").is_file()
    assert (tmp_path / "scene" / "scores.json").is_file()
