"""``eprogdr.cli_support``: outside a terminal, training prints one line per log step with its share of
the run and an ETA; durations read as seconds, minutes or hours."""

from __future__ import annotations

import io
import re

from rich.console import Console

from eprogdr.cli_support import _duration, train_with_live_table


def test_durations_read_in_the_unit_that_fits():
    assert [_duration(s) for s in (42.0, 720.0, 12600.0)] == ["42 s", "12 min", "3.5 h"]


def test_training_lines_outside_a_terminal_carry_the_share_and_an_eta(monkeypatch):
    clock = iter([0.0, 10.0, 20.0, 30.0])
    monkeypatch.setattr("eprogdr.cli_support.time.monotonic", lambda: next(clock))
    buf = io.StringIO()
    console = Console(file=buf, force_terminal=False, width=200)

    def train(on_log):
        for step in (10, 20, 30):
            on_log(step, 100, {"loss": 1.0 / step, "images_per_s": 5.0})
        on_log(40, 100, {"loss": 0.1, "images_per_s": 5.0, "val": 0.5})
        return "done"

    out = train_with_live_table(
        train,
        label="train",
        max_steps=100,
        shown=("loss",),
        val_key="val",
        describe_val=lambda v: f"validation {v['val']:.2f}",
        console=console,
        main=True,
    )
    lines = [ln for ln in buf.getvalue().splitlines() if ln.startswith("step")]
    assert out == "done" and len(lines) == 4
    assert lines[0].startswith("step 10/100 (10 %)") and "ETA" not in lines[0]
    # 10 steps per 10 s after the first line: 80 steps to go at step 20 are 80 s.
    assert re.match(r"step 20/100 \(20 %, ETA 80 s\): loss 0\.0500", lines[1]), lines[1]
    assert "ETA 70 s" in lines[2] and lines[3].endswith("validation 0.50")
