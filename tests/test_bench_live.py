"""bench/live.py adds a scene's views one at a time and prints the seconds per view by stage, then runs
`sceneopt run` and `sceneopt next-view` on it, with its two targets: one row per view, and the worst
fusion + logging time it reports is the largest of its rows."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_live_times_every_view_and_the_next_view_command(tiny_multiview_dataset):
    scene = Path(tiny_multiview_dataset) / "test" / "000000"
    cmd = [sys.executable, "bench/live.py", "--scene", str(scene), "--depth", "--samples", "32"]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    rows = [line.split("│")[1:-1] for line in out.splitlines() if re.match(r"^│\s+\d+\s+│", line)]
    n_views = len(list(scene.glob("rgb/*.png")))
    assert [int(c[0]) for c in rows] == list(range(n_views)), out
    worst = max(float(c[-1]) for c in rows)
    m = re.search(r"fusion \+ logging <= 1\.0 s per view \(worst\): ([0-9.]+) s: (ok|MISSED)", out)
    assert m and float(m.group(1)) == pytest.approx(worst, abs=0.006), out
    m = re.search(r"sceneopt next-view <= 30\.0 s .*: ([0-9.]+) s: (ok|MISSED)", " ".join(out.split()))
    assert m and float(m.group(1)) > 0, out
