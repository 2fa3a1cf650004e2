"""bench/training_ab.py: two runs' validation curves side by side, the differences at the last step both
reached, and one line for a folder that is not a run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(folder: Path, vals: dict[int, tuple[float, float]], images_per_s: float) -> Path:
    folder.mkdir()
    lines = [{"step": 10, "time": 1000.0, "loss": 9.0, "images_per_s": images_per_s}]
    for step, (coord, add) in vals.items():
        lines.append({"step": step, "time": 1000.0 + 6 * step, "val/coord": coord, "val/add_s_0.1d": add})
    (folder / "metrics.jsonl").write_text("".join(json.dumps(d) + "\n" for d in lines))
    return folder


def _bench(*args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "bench/training_ab.py", *args]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_the_curves_side_by_side_and_the_difference_at_the_last_common_step(tmp_path):
    ref = _run(tmp_path / "ref", {200: (0.6, 0.1), 400: (0.5, 0.2)}, 17.0)
    other = _run(tmp_path / "b", {200: (0.55, 0.3)}, 20.0)
    r = _bench(str(ref), str(other), "--markdown")
    assert r.returncode == 0, r.stderr
    cells = [[c.strip() for c in line.split("|")[1:-1]] for line in r.stdout.splitlines()]
    rows = {c[0]: c[1:] for c in cells}
    assert rows["200"] == ["0.600", "0.100", "20.0", "0.550", "0.300", "20.0"]
    assert rows["400"] == ["0.500", "0.200", "40.0", "–", "–", "–"]
    assert rows["images/s"][2] == "17.0" and rows["images/s"][5] == "20.0"
    assert rows["Δ vs ref, last common step"][3:] == ["-0.050", "+0.200", "@200"]


def test_a_folder_without_metrics_is_one_line(tmp_path):
    r = _bench(str(tmp_path))
    assert r.returncode == 2
    want = f"error: {tmp_path / 'metrics.jsonl'}: no such file (expected the run folder of eprogdr train)"
    assert r.stderr.strip() == want
