"""bench/pipeline.py runs (tiny checkpoints on the tiny dataset) and prints its one table and the checks."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_pipeline_runs(tiny_multiview_dataset, tiny_checkpoints, tiny_train_dataset, tmp_path):
    from eprogdr.detector.config import load_detector_config
    from eprogdr.detector.trainer import train_detector

    train_detector(
        load_detector_config(ROOT / "configs" / "detector_tiny.yaml"), tiny_train_dataset, tmp_path / "det"
    )
    cmd = [
        sys.executable,
        "bench/pipeline.py",
        "--dataset",
        str(tiny_multiview_dataset),
        "--estimator",
        str(tiny_checkpoints["phase2"]),
        "--detector",
        str(tmp_path / "det" / "best.pt"),
        "--samples",
        "16",
        "--json",
        str(tmp_path / "bench.json"),
    ]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "bench/pipeline.py: single view vs fused on held-out scenes" in r.stdout
    for line in (
        "target gt boxes, depth on, known cameras",
        "target detector boxes, depth off, unknown cameras",
        "target whole job, detector boxes, depth on, known cameras",
        "target detector recall@IoU0.5",
        "target unknown cameras: worst scene",
    ):
        assert line in r.stdout
    rows = json.loads((tmp_path / "bench.json").read_text())
    cells = {(b, d) for b in ("gt", "detector") for d in ("on", "off")}
    assert {(x["boxes"], x["depth"]) for x in rows} == cells
    for x in rows:
        for key in ("single", "fused known", "fused unknown"):
            assert all(0.0 <= v <= 1.0 for v in x[key]), (key, x[key])
        n, total = x["fused detections known"]
        assert 0 <= n <= total
    assert (tmp_path / "bench.json").is_file()
