"""bench/pipeline.py runs (tiny checkpoints on the tiny dataset) and prints its one table and the checks."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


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
    assert "bench/pipeline.py: the whole job on held-out scenes" in r.stdout
    for line in (
        "target gt boxes, known cameras",
        "target detector boxes, unknown cameras",
        "target detector recall@IoU0.5",
        "target gt boxes: 5-view scene",
    ):
        assert line in r.stdout
    assert (tmp_path / "bench.json").is_file()
