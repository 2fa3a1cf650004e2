"""bench/next_view.py runs its closed loop (one scene, two added views) and prints its table, the
per-stage seconds and the targets, with the AR of every policy in [0, 1] and equal at the start."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_next_view_runs(tmp_path):
    cmd = [
        sys.executable,
        "bench/next_view.py",
        "--scenes",
        "1",
        "--add",
        "2",
        "--candidates",
        "8",
        "--dataset",
        str(tmp_path / "data"),
        "--json",
        str(tmp_path / "nv.json"),
    ]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    for line in ("AR against added views", "seconds per added view", "target NBV with 1 added views"):
        assert line in r.stdout
    ar = json.loads((tmp_path / "nv.json").read_text())["ar"]
    assert set(ar) == {"nbv", "random", "farthest"}
    starts = {a[0][0] for a in ar.values()}
    assert len(starts) == 1  # every policy starts from the same two views
    assert all(len(a[0]) == 3 and all(0.0 <= x <= 1.0 for x in a[0]) for a in ar.values())
