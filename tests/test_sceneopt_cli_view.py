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


def test_web_viewer_url_names_the_grpc_proxy():
    from urllib.parse import parse_qs, urlsplit

    from sceneopt.outputs.viewer import web_viewer_url

    url = urlsplit(web_viewer_url(9090, 9876))
    assert (url.scheme, url.netloc) == ("http", "127.0.0.1:9090")
    assert parse_qs(url.query)["url"] == ["rerun+http://127.0.0.1:9876/proxy"]


def test_web_viewer_serves_on_the_given_port_and_prints_the_recording_url(rrd):
    from urllib.parse import parse_qs, urlsplit

    port, grpc = _free_port(), _free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "sceneopt.cli", "view", str(rrd), "--web", "--port", str(port)]
    proc = subprocess.Popen(
        [*cmd, "--grpc-port", str(grpc)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        first, second = proc.stdout.readline(), proc.stdout.readline()
        url = next(w for w in first.split() if w.startswith("http://"))
        assert urlsplit(url).netloc == f"127.0.0.1:{port}"
        # The printed address opens the recording: it names the gRPC proxy that streams it.
        assert parse_qs(urlsplit(url).query)["url"] == [f"rerun+http://127.0.0.1:{grpc}/proxy"]
        assert f"-L {port}:127.0.0.1:{port}" in second and f"-L {grpc}:127.0.0.1:{grpc}" in second
        for p in (port, grpc):
            with socket.create_connection(("127.0.0.1", p), timeout=5):
                pass
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    # rerun's own log line names the same proxy (it writes localhost where we write 127.0.0.1).
    theirs = next(
        w for line in err.splitlines() if "connect at" in line for w in line.split() if "?url=" in w
    )
    ours = parse_qs(urlsplit(url).query)["url"][0]
    assert parse_qs(urlsplit(theirs).query)["url"][0].replace("localhost", "127.0.0.1") == ours
