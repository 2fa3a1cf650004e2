"""The rerun viewer as a child process: a native window on a recording, or the web viewer on 127.0.0.1.

The viewer is the ``rerun`` binary that rerun-sdk ships, run as a child that dies with this process
(``eprogdr.processes.dies_with_parent``). rerun prints ``Error: ...`` and exits 0 when it cannot
start, so its stderr is relayed and read. The web viewer needs two ports: the HTTP port that serves
the viewer's page and the gRPC port that streams the recording into it; the page opens the
recording only when its address names the gRPC proxy (:func:`web_viewer_url`), and a remote user
forwards both ports (``ssh -L 9090:127.0.0.1:9090 -L 9876:127.0.0.1:9876 HOST``).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import quote

from eprogdr.processes import dies_with_parent


def web_viewer_url(web_port: int, grpc_port: int, host: str = "127.0.0.1") -> str:
    """The address that opens the served recording in a browser (the bare HTTP address opens rerun's
    empty welcome page): ``http://HOST:WEB/?url=rerun+http://HOST:GRPC/proxy``, URL-encoded."""
    source = f"rerun+http://{host}:{int(grpc_port)}/proxy"
    return f"http://{host}:{int(web_port)}/?url={quote(source, safe='')}"


def rerun_command() -> list[str]:
    """The command that runs the ``rerun`` viewer shipped with rerun-sdk: its binary itself when it is
    there (``python -m rerun_cli`` would start it as a grandchild, which outlives a killed parent)."""
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform == "win32" else "rerun")
        if binary.is_file() and os.access(binary, os.X_OK) and sys.platform != "darwin":
            return [str(binary)]
    except ImportError:
        pass
    return [sys.executable, "-m", "rerun_cli"]


class ViewerError(RuntimeError):
    """The viewer could not start or stopped with an error; the message says what to do."""


def has_display() -> bool:
    """Whether a native window can open: always on macOS/Windows, on Linux with X11 or Wayland."""
    if sys.platform in ("darwin", "win32"):
        return True
    return any(os.environ.get(v) for v in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


def check_port_free(port: int, what: str) -> None:
    """Raise ViewerError if ``port`` on 127.0.0.1 cannot be bound (in use, or not allowed)."""
    if not 0 < int(port) < 65536:
        raise ViewerError(f"{what} port {port} is not in 1..65535")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind(("127.0.0.1", int(port)))
        except OSError as exc:
            raise ViewerError(
                f"{what} port {port} on 127.0.0.1 is not free ({exc.strerror}); pick another"
            ) from None


def _run_viewer(cmd: list[str], ready: Callable[[], bool] | None, on_ready: Callable[[], None] | None) -> int:
    """Run the viewer, relaying its stderr; an ``Error:`` line or a non-zero status is a failure.

    rerun's viewer prints ``Error: ...`` and exits 0 when it cannot start (no display, port taken),
    so the status alone does not tell. ``ready`` is polled until true (the web server answering),
    then ``on_ready`` runs once.
    """
    # The viewer (and its web server) dies with this process, even one stopped by SIGTERM or SIGKILL.
    proc = subprocess.Popen(
        cmd, stderr=subprocess.PIPE, text=True, errors="replace", preexec_fn=dies_with_parent()
    )
    previous = signal.getsignal(signal.SIGTERM)

    def on_sigterm(signum, frame) -> None:  # and SIGTERM ends it cleanly where PDEATHSIG does not exist
        proc.terminate()
        raise SystemExit(128 + signum)

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_sigterm)
    errors: list[str] = []

    def relay() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            sys.stderr.write(line)
            if "Error:" in line or "error:" in line.split("]", 1)[0]:
                errors.append(line.strip())

    thread = threading.Thread(target=relay, daemon=True)
    thread.start()
    try:
        if ready is not None:
            while proc.poll() is None and not ready():
                time.sleep(0.1)
            if proc.poll() is None and on_ready is not None:
                on_ready()
        code = proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        proc.wait()
        return 0
    finally:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, previous)
    thread.join(timeout=2)
    if errors:
        raise ViewerError(f"the rerun viewer failed: {errors[-1]}")
    if code != 0:
        raise ViewerError(f"the rerun viewer exited with status {code}")
    return 0


def open_viewer(rrd_path: str | Path) -> int:
    """Open the native rerun viewer on a saved recording; blocks until it is closed.

    Raises ViewerError when there is no display (pointing at ``--web``) or the viewer fails.
    """
    if not has_display():
        raise ViewerError(
            "no display to open a window on (DISPLAY/WAYLAND_DISPLAY unset); "
            "use `sceneopt view FILE --web` and open the printed address in a browser"
        )
    return _run_viewer([*rerun_command(), str(rrd_path)], None, None)


def _answers(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.settimeout(0.2)
        return sock.connect_ex(("127.0.0.1", int(port))) == 0


def serve_web_viewer(
    rrd_path: str | Path,
    *,
    web_port: int = 9090,
    grpc_port: int = 9876,
    on_ready: Callable[[], None] | None = None,
) -> int:
    """Serve the web viewer for a saved recording on 127.0.0.1 only (never on all interfaces).

    Blocks until interrupted. Both ports are checked first (ViewerError if taken); ``on_ready`` runs
    once the web server answers, so "serving" is printed only when it is true.
    """
    check_port_free(web_port, "web viewer")
    check_port_free(grpc_port, "gRPC")
    cmd = [
        *rerun_command(),
        str(rrd_path),
        "--serve-web",
        "--bind",
        "127.0.0.1",
        "--web-viewer-port",
        str(web_port),
        "--port",
        str(grpc_port),
    ]
    return _run_viewer(cmd, lambda: _answers(web_port), on_ready)
