"""``sceneopt demo``: a fresh scene rendered and run end to end; its recording is read back.

With the tiny checkpoints (fast, ground-truth boxes); with the shipped demo checkpoints when they are
installed (the README's first command, timed against its 2-minute promise).
"""

from __future__ import annotations

import time
from pathlib import Path

from rerun.chunk import RrdReader
from typer.testing import CliRunner

from eprogdr.bop.dataset import BopDataset
from sceneopt.cli import app

runner = CliRunner()


def _flat(r) -> str:
    return " ".join(r.output.split())


def _entities(rrd: Path) -> set[str]:
    return set(RrdReader(rrd).store().schema().entity_paths())


def test_demo_with_tiny_checkpoints(tiny_checkpoints, tmp_path):
    out = tmp_path / "demo"
    args = [
        "demo",
        "--out",
        str(out),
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
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    text = _flat(r)
    assert "rendering a scene of objects [1, 3, 5, 6]: 3 views at 320x240 (seed 14)" in text
    assert "single-view vs multi-view (BOP19)" in text and "demo: " in text
    ds = BopDataset(out / "dataset")
    assert len(ds.scene("test", 0).images) == 3
    entities = _entities(out / "run" / "scene.rrd")
    assert "/scene_000000/world/cameras/view_000000/pinhole/boxes" in entities
    assert any(e.endswith("/mesh") for e in entities)
    # Run again: the demo replaces its own folder.
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output


def test_demo_refuses_a_folder_it_did_not_write(tmp_path):
    (tmp_path / "mine.txt").write_text("keep me")
    r = runner.invoke(app, ["demo", "--out", str(tmp_path), "--detector", "gt"])
    # the folder is refused, never replaced; the old spelling of --gt-boxes still works, with a note
    assert r.exit_code == 2 and "not a demo's" in _flat(r)
    assert "note: --detector gt is deprecated, use --gt-boxes" in _flat(r)
    assert (tmp_path / "mine.txt").read_text() == "keep me"


def test_the_shipped_demo(tmp_path):
    t0 = time.perf_counter()
    r = runner.invoke(app, ["demo", "--out", str(tmp_path / "demo")])
    seconds = time.perf_counter() - t0
    assert r.exit_code == 0, r.output
    assert "single-view vs multi-view (BOP19)" in _flat(r)
    assert "/scene_000000/world/cameras/view_000004/pinhole/boxes" in _entities(
        tmp_path / "demo" / "run" / "scene.rrd"
    )
    assert seconds < 180  # the 2-minute promise, with a margin for a loaded test machine
