"""``--viewer web``: this process serves Rerun's gRPC endpoint and the web viewer, and every role streams to it.

A headless host (a cluster's learner node, a machine without a display) cannot show the desktop viewer, so the
process that lives as long as the run (``asrse3 train``'s supervisor, or ``asrse3 metrics``) serves:

- a gRPC server (``viz.grpc_port``, default 9876) that the roles' ``connect_grpc`` streams into; it buffers up
  to ``viz.server_memory`` of data (the oldest is dropped first) and sends a browser that connects the newest
  data first, so a page opened late starts at the live edge instead of replaying the run from its start;
- the web viewer (``viz.web_port``, default 9090), a static page that connects to that server.

Both are the ``rerun`` CLI's (``rerun --serve-web``) in a child process, because only the CLI takes a bind
address: they listen on ``viz.bind`` (127.0.0.1; the SSH tunnel needs nothing else), where the SDK's in-process
servers listen on every interface. The CLI runs with ``TELEMETRY_ENABLED=false``.

``serve`` returns the urls and prints where to point a browser, with the SSH tunnel for a remote host. Nothing
waits on a browser: the servers stop with the process.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

from common.errors import UsageError

START_SECONDS = 20.0  # how long the rerun server may take to listen


@dataclass
class WebViewer:
    """The served endpoints: ``grpc_url`` for the roles' ``viz.connect``, ``page_url`` for a browser."""

    grpc_url: str
    page_url: str
    grpc_port: int
    web_port: int
    rec: Any  # a rerun.RecordingStream connected to the server: it sends the default blueprint
    proc: subprocess.Popen  # the rerun CLI serving both

    def close(self) -> None:
        """Flush the blueprint stream and stop the server (the roles have stopped streaming by now)."""
        self.rec.disconnect()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def hint(self) -> str:
        """Where to point a browser, here and through an SSH tunnel from another machine."""
        host = socket.gethostname()
        return (
            f"Rerun web viewer: open {self.page_url}\n"
            f"  from another machine: ssh -N -L {self.web_port}:localhost:{self.web_port} "
            f"-L {self.grpc_port}:localhost:{self.grpc_port} {host}  (then open the same url there)"
        )


def page_url(web_port: int, grpc_url: str) -> str:
    """The web viewer's url with the gRPC server to connect to (``?url=``)."""
    return f"http://localhost:{web_port}/?url={quote(grpc_url, safe='')}"


def has_display() -> bool:
    """Whether a desktop viewer could open a window here (an X11 or Wayland display is set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform == "darwin"


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when this process dies, even by SIGKILL (Linux prctl)."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG


def _wait_listening(proc: subprocess.Popen, host: str, port: int) -> None:
    """Return once ``host:port`` accepts; a ``UsageError`` when the server exited or is too slow."""
    deadline = time.monotonic() + START_SECONDS
    while time.monotonic() < deadline and proc.poll() is None:
        with socket.socket() as s:
            if s.connect_ex((host, port)) == 0:
                return
        time.sleep(0.1)
    proc.kill()
    raise UsageError(
        f"the Rerun server did not listen on port {port} within {START_SECONDS:.0f} s (is the port in use? "
        "set viz.grpc_port and viz.web_port)"
    )


def serve(
    run: str,
    grpc_port: int = 9876,
    web_port: int = 9090,
    memory: str = "1GiB",
    blueprint: Any = None,
    bind: str = "127.0.0.1",
) -> WebViewer:
    """Serve the run's recording over gRPC and the web viewer next to it on ``bind`` (a ``rerun --serve-web``
    child process, newest data first to a new viewer) and send it ``blueprint`` as the default layout."""
    import rerun as rr

    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    cmd = [
        exe, "--serve-web", "--bind", bind, "--port", str(grpc_port), "--web-viewer-port", str(web_port),
        "--server-memory-limit", memory, "--newest-first",
    ]  # fmt: skip
    proc = subprocess.Popen(
        cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        env={**os.environ, "TELEMETRY_ENABLED": "false"}, start_new_session=True,
        preexec_fn=_die_with_parent if sys.platform == "linux" else None,
    )  # fmt: skip
    host = "127.0.0.1" if bind in ("127.0.0.1", "0.0.0.0", "::", "localhost") else bind
    _wait_listening(proc, host, grpc_port)
    _wait_listening(proc, host, web_port)
    grpc_url = f"rerun+http://{host}:{grpc_port}/proxy"
    rec = rr.RecordingStream("asrse3", recording_id=run)
    rec.connect_grpc(grpc_url, default_blueprint=blueprint)
    local = grpc_url.replace("127.0.0.1", "localhost")
    return WebViewer(grpc_url, page_url(web_port, local), grpc_port, web_port, rec, proc)


VIEWER_MODES = ("auto", "desktop", "web")


class Viewer:
    """What ``asrse3 train --viewer`` runs in the supervisor: the gRPC server every role streams to (alive
    until every role has stopped, so no role ever waits on a viewer), the web viewer or a spawned desktop
    viewer connected to it. ``close`` never waits on the desktop viewer: it stays open for the user."""

    def __init__(self, server: WebViewer, desktop: subprocess.Popen | None) -> None:
        self.server, self.desktop = server, desktop

    def close(self) -> None:
        if self.desktop is not None and self.desktop.poll() is None:
            print(
                "asrse3 train: the Rerun viewer keeps what it received; close it when done", file=sys.stderr
            )
        self.server.close()


def start_viewer(cfg: Any, mode: str, blueprint: Any = None) -> Viewer:
    """Serve the run for ``mode`` and point ``cfg.viz`` at the server; prints where to look. Without a display
    (``auto`` or ``desktop``) it serves the web viewer, with a one-line note."""
    import shutil

    if mode not in VIEWER_MODES:
        raise ValueError(f"--viewer must be one of {', '.join(VIEWER_MODES)}, got {mode!r}")
    if mode != "web" and not has_display():
        print("asrse3 train: no display here (DISPLAY is unset), so serving the web viewer", file=sys.stderr)
        mode = "web"
    v = cfg.viz
    server = serve(cfg.run.name, v.grpc_port, v.web_port, v.server_memory, blueprint, v.bind)
    v.enabled, v.connect = True, server.grpc_url
    desktop = None
    if mode == "desktop":
        rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
        desktop = subprocess.Popen(
            [rerun, server.grpc_url], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip
        print(f"asrse3 train: Rerun viewer started, streaming from {server.grpc_url}", file=sys.stderr)
    else:
        print(server.hint(), file=sys.stderr, flush=True)
    return Viewer(server, desktop)


def prepare_viz(cfg: Any, recordings: Path, viewer: str | None, rerun_save: str | None) -> Viewer | None:
    """``asrse3 train``'s Rerun set-up, written into ``cfg.viz`` before the roles read it: ``--viewer MODE``
    serves (``start_viewer``); else ``--rerun-save [RRD]`` or ``viz.enabled`` records .rrd files, by default
    into the run folder's ``recordings/``."""
    from common.actions import grid_from_config
    from common.viz import blueprint

    if viewer is not None:
        return start_viewer(cfg, viewer, blueprint(list(range(cfg.viz.actors)), grid_from_config(cfg.env)))
    v = cfg.viz
    if rerun_save is not None:
        v.enabled, v.save = True, str(Path(rerun_save).resolve()) if rerun_save else ""
    if v.enabled and not v.connect and not v.save:
        v.save = str(Path(recordings) / f"{cfg.run.name}.rrd")
    return None
