"""``sceneopt view``: a non-zero exit and one clear line when the viewer cannot start; ``--port``."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from sceneopt.cli import app


@pytest.fixture
def rrd(tmp_path):
    import rerun as rr

    path = tmp_path / "t.rrd"
    rec = rr.RecordingStream("sceneopt-test", recording_id="t")
    rec.save(path)
    rec.log("p", rr.Points3D([[0.0, 0.0, 0.0]]))
    rec.flush()
    rec.disconnect()
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_no_display_exits_non_zero_and_points_at_web(rrd, monkeypatch):
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    r = CliRunner().invoke(app, ["view", str(rrd)])
    assert r.exit_code == 1, r.output
    assert "no display" in r.output and "--web" in r.output


def test_web_port_taken_exits_non_zero(rrd):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = CliRunner().invoke(app, ["view", str(rrd), "--web", "--port", str(port)])
    assert r.exit_code == 1, r.output
    assert f"port {port}" in r.output and "not free" in r.output
    assert "serving" not in r.output


def test_missing_recording_with_brackets_in_its_path(tmp_path):
    path = tmp_path / "runs[2024]" / "scene.rrd"
    r = CliRunner().invoke(app, ["view", str(path)])
    assert r.exit_code == 2
    assert "runs[2024]" in r.output


def test_web_viewer_serves_on_the_given_port(rrd):
    port, grpc = _free_port(), _free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "sceneopt.cli", "view", str(rrd), "--web", "--port", str(port)]
    proc = subprocess.Popen(
        [*cmd, "--grpc-port", str(grpc)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        env=env,
    )
    try:
        line = proc.stdout.readline()
        assert f"http://127.0.0.1:{port}" in line
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass
    finally:
        proc.terminate()
        proc.wait(timeout=20)
