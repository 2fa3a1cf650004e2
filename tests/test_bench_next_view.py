"""bench/next_view.py runs its closed loop (one scene, added views) with each source and prints its
table, the per-stage seconds and the targets, with the AR of every policy in [0, 1] and equal at the
start (every policy starts from the same two views)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eprogdr.bop.dataset import BopDataset, load_depth, load_rgb

ROOT = Path(__file__).resolve().parents[1]


def _run(tmp_path: Path, source: str, add: int, candidates: int) -> tuple[str, dict]:
    cmd = [
        sys.executable,
        "bench/next_view.py",
        "--source",
        source,
        "--scenes",
        "1",
        "--add",
        str(add),
        "--candidates",
        str(candidates),
        "--dataset",
        str(tmp_path / "data"),
        "--json",
        str(tmp_path / "nv.json"),
    ]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    return r.stdout, json.loads((tmp_path / "nv.json").read_text())


def _check(out: dict, source: str, add: int) -> None:
    ar = out[source]["ar"]
    assert set(ar) == {"nbv", "random", "farthest"}
    assert len({a[0][0] for a in ar.values()}) == 1
    assert all(len(a[0]) == add + 1 and all(0.0 <= x <= 1.0 for x in a[0]) for a in ar.values())


@pytest.mark.slow
def test_bench_next_view_runs_on_simulated_distributions(tmp_path):
    stdout, out = _run(tmp_path, "simulated", add=2, candidates=8)
    flat = " ".join(stdout.split())  # rich wraps the table titles at the console's width
    for line in ("simulated, view-dependent", "seconds per added view", "target NBV with 1 added views"):
        assert line in flat
    assert set(out) == {"simulated"}
    _check(out, "simulated", 2)


@pytest.mark.slow
def test_bench_next_view_runs_the_shipped_estimator_on_rendered_views(tmp_path):
    stdout, out = _run(tmp_path, "estimator", add=1, candidates=4)
    flat = " ".join(stdout.split())  # rich wraps the table titles at the console's width
    assert "estimator demo, detector demo, RGB-D" in flat and "estimator: target NBV" in flat
    _check(out, "estimator", 1)
    secs = out["estimator"]["seconds"]["nbv"][0]
    assert {"render", "detect", "estimate", "fuse", "choose", "score"} == set(secs)
    assert all(v > 0 for v in secs.values())
    # the scene renderer draws a starting view as synth wrote it: the added views are the same scene
    spec = importlib.util.spec_from_file_location("bench_next_view", ROOT / "bench" / "next_view.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    root = tmp_path / "data" / "640x480"
    rec = BopDataset(root).image("test", 0, 1)
    renderer = bench.SceneRenderer(bench.synth_config(1, 808, (640, 480)), 0)
    img = renderer.render(1)
    assert np.array_equal(img.rgb, load_rgb(rec))
    assert np.allclose(renderer.depth_m(img), load_depth(rec), atol=1e-6)
