"""The examples and the README's demo run as they are, and what they print holds numbers that are true.

Whole scripts: marked slow (``make test-all`` and CI run them; ``make test`` leaves them out).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _run(cmd: list[str], **kwargs) -> str:
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600, **kwargs)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def test_pnp_example(tmp_path):
    stdout = _run([sys.executable, "examples/pnp_to_distribution_file.py", str(tmp_path / "d.npz")])
    assert "wrote 6 distributions" in stdout and (tmp_path / "d.npz").is_file()


def test_fuse_scene_example(tmp_path):
    stdout = _run([sys.executable, "examples/fuse_scene.py", str(tmp_path)])
    ar, vsd, mssd, mspd = map(
        float, re.search(r"AR ([\d.]+) \(VSD ([\d.]+), MSSD ([\d.]+), MSPD ([\d.]+)\)", stdout).groups()
    )
    # BOP19's AR is the mean of its three parts; simulated realistic distributions fuse well.
    assert ar == pytest.approx((vsd + mssd + mspd) / 3, abs=1.5e-3) and ar > 0.5
    assert (tmp_path / "scene.json").is_file() and (tmp_path / "scene.rrd").is_file()


def test_demo_script(tmp_path, tiny_checkpoints):
    # `make demo`'s script, with the tiny checkpoints and ground-truth boxes in place of the shipped ones.
    env = {**os.environ, "BIN": str(Path(sys.executable).parent), "COLUMNS": "120"}
    args = [
        "--estimator",
        str(tiny_checkpoints["phase2"]),
        "--gt-boxes",
        "--views",
        "3",
        "--width",
        "320",
        "--height",
        "240",
        "--samples",
        "32",
    ]
    stdout = _run(["bash", "examples/demo.sh", str(tmp_path / "demo"), *args], env=env)
    assert "single-view vs multi-view (BOP19)" in stdout
    assert "Open the scene with:" in stdout and (tmp_path / "demo" / "run" / "scene.rrd").is_file()
    scores = json.loads((tmp_path / "demo" / "run" / "scores.json").read_text())
    for view in ("single-view", "multi-view"):
        ar = scores[view]["bop19_average_recall"]
        assert 0.0 <= ar <= 1.0 and f"{ar:.3f}" in stdout, view  # the printed table is the file's


def test_simulated_fusion_script(tmp_path):
    env = {**os.environ, "BIN": str(Path(sys.executable).parent), "COLUMNS": "120"}
    stdout = _run(["bash", "examples/simulated_fusion.sh", str(tmp_path)], env=env)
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


# The examples of the whole job, with the tiny checkpoints (the shipped ones are their default).
def _tiny(tiny_checkpoints) -> list[str]:
    return ["--estimator", str(tiny_checkpoints["phase2"]), "--samples", "32"]


def test_estimate_one_image_example(tmp_path, tiny_checkpoints):
    stdout = _run(
        [
            sys.executable,
            "examples/estimate_one_image.py",
            str(tmp_path),
            *_tiny(tiny_checkpoints),
            "--width",
            "320",
            "--height",
            "240",
        ]
    )
    assert (tmp_path / "one_image.npz").is_file()
    errors = [float(x) for x in re.findall(r"([\d.]+) cm from the ground truth", stdout)]
    wrote = int(re.search(r"wrote (\d+) distributions", stdout).group(1))
    assert len(errors) == wrote > 0 and all(np.isfinite(errors))


def test_scene_from_images_example(tmp_path, tiny_checkpoints):
    stdout = _run(
        [
            sys.executable,
            "examples/scene_from_images.py",
            str(tmp_path),
            *_tiny(tiny_checkpoints),
            "--gt-boxes",
        ]
    )
    assert (tmp_path / "images" / "cameras.json").is_file()
    assert (tmp_path / "run" / "sceneopt_run.json").is_file()
    objects = re.findall(r"object \d+: obj (\d+) at \[(.+?)\] m", stdout)
    assert objects and all(len(t.split(",")) == 3 for _, t in objects)
    from sceneopt.outputs.export import load_scene_json

    (scene,) = load_scene_json(tmp_path / "run" / "scene.json")
    assert len(objects) == len(scene.objects)  # every object of the scene is printed
    assert "seconds:" in stdout


def test_incremental_views_example(tmp_path, tiny_checkpoints):
    stdout = _run([sys.executable, "examples/incremental_views.py", str(tmp_path), *_tiny(tiny_checkpoints)])
    after = re.findall(r"after view (\d+): (\d+) detections, (\d+) objects, error (\S+)", stdout)
    assert [int(v) for v, *_ in after] == list(range(4))
    counts = [int(n) for _, _, n, _ in after]
    assert counts == sorted(counts) and counts[-1] > 0  # objects are only ever added
    assert all(np.isfinite(float(e)) for *_, e in after)


def test_visualize_result_example(tmp_path, tiny_checkpoints):
    stdout = _run(
        [
            sys.executable,
            "examples/visualize_result.py",
            str(tmp_path),
            *_tiny(tiny_checkpoints),
            "--gt-boxes",
            "--samples-shown",
            "8",
        ]
    )
    from rerun.chunk import RrdReader

    assert "open it with" in stdout
    entities = set(RrdReader(tmp_path / "scene.rrd").store().schema().entity_paths())
    assert "/scene_000000/world/cameras/view_000000/pinhole/boxes" in entities
