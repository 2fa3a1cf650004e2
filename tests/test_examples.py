"""The examples and the README's demo run as they are."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd: list[str], **kwargs) -> str:
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600, **kwargs)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def test_pnp_example(tmp_path):
    stdout = _run([sys.executable, "examples/pnp_to_distribution_file.py", str(tmp_path / "d.npz")])
    assert "wrote 6 distributions" in stdout and (tmp_path / "d.npz").is_file()


def test_fuse_scene_example(tmp_path):
    stdout = _run([sys.executable, "examples/fuse_scene.py", str(tmp_path)])
    assert "AR " in stdout
    assert (tmp_path / "scene.json").is_file() and (tmp_path / "scene.rrd").is_file()


def test_demo_script(tmp_path):
    env = {**os.environ, "BIN": str(Path(sys.executable).parent), "COLUMNS": "120"}
    stdout = _run(["bash", "examples/demo.sh", str(tmp_path)], env=env)
    # The ground truth scores 1.0 (printed first); then the fused scene's table.
    assert "== ground truth as results ==" in stdout and "== multi-view fusion" in stdout
    assert (tmp_path / "sceneopt" / "results.csv").is_file() and (
        tmp_path / "sceneopt" / "scene.rrd"
    ).is_file()
    import json

    gt = json.loads((tmp_path / "gt_scores.json").read_text())
    assert gt["bop19_average_recall"] == 1.0
    # The single-view baseline it promises is scored, and the output says how to read the counts.
    assert "== single-view baseline" in stdout and "How to read this" in stdout
    single = json.loads((tmp_path / "single_view_scores.json").read_text())["bop19_average_recall"]
    fused = json.loads((tmp_path / "sceneopt_scores.json").read_text())["bop19_average_recall"]
    assert fused > single
