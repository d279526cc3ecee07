"""``--viewer web``: this process serves Rerun's gRPC endpoint and the web viewer, and every role streams to it.

A headless host (a cluster's learner node, a machine without a display) cannot show the desktop viewer, so the
process that lives as long as the run (``asrse3 train``'s supervisor, or ``asrse3 metrics``) serves:

- a gRPC server (``viz.grpc_port``, default 9876) that the roles' ``connect_grpc`` streams into; it buffers up
  to ``viz.server_memory`` of the newest data (1 MiB; the oldest is dropped first) and sends it to a browser
  that connects, newest first, so a page opened late starts at the live edge instead of replaying the run;
- the web viewer (``viz.web_port``, default 9090), a static page that connects to that server; the run's
  layout (blueprint) is sent again every ``BLUEPRINT_SECONDS`` so that a late browser gets it among the newest.

Both are the ``rerun`` CLI's (``rerun --serve-web``) in a child process, because only the CLI takes a bind
address: they listen on ``viz.bind`` (127.0.0.1; the SSH tunnel needs nothing else), where the SDK's in-process
servers listen on every interface. The CLI's page server listens on a loopback port of its own behind
``common.ops.webpage.PageServer`` (``viz.web_port``), which keeps the browser from reaching outside hosts
(fonts, the viewer's analytics and update check). The CLI, and a desktop viewer, run with Rerun's analytics
off without touching the user's settings: ``XDG_CONFIG_HOME`` points at a folder of this process whose
``rerun/analytics.json`` says ``analytics_enabled: false`` (removed when the server stops).

``serve`` returns the urls and prints where to point a browser, with the SSH tunnel for a remote host. Nothing
waits on a browser: the servers stop with the process.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

from common.errors import UsageError
from common.ops.webpage import PageServer

START_SECONDS = 20.0  # how long the rerun server may take to listen
# The server sends a late browser the newest data first, so a blueprint sent once at the start would reach it
# last: the layout is sent again this often (as the default, never over a layout the user changed).
BLUEPRINT_SECONDS = 10.0


@dataclass
class WebViewer:
    """The served endpoints: ``grpc_url`` for the roles' ``viz.connect``, ``page_url`` for a browser."""

    grpc_url: str
    page_url: str
    grpc_port: int
    web_port: int
    rec: Any  # a rerun.RecordingStream connected to the server: it sends the default blueprint
    proc: subprocess.Popen  # the rerun CLI serving both
    page: PageServer  # the page on web_port, in front of the CLI's
    env: dict[str, str]  # the environment of Rerun processes: analytics off (``rerun_env``)
    stop: threading.Event  # ends the blueprint's resending

    def close(self) -> None:
        """Flush the blueprint stream and stop the servers (the roles have stopped streaming by now)."""
        self.stop.set()
        self.rec.disconnect()
        self.page.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        shutil.rmtree(self.env["XDG_CONFIG_HOME"], ignore_errors=True)

    def hint(self) -> str:
        """Where to point a browser, here and through an SSH tunnel from another machine."""
        host = socket.gethostname()
        return (
            f"Rerun web viewer: open {self.page_url}\n"
            f"  from another machine: ssh -N -L {self.web_port}:localhost:{self.web_port} "
            f"-L {self.grpc_port}:localhost:{self.grpc_port} {host}  (then open the same url there)"
        )


def page_url(web_port: int, grpc_url: str) -> str:
    """The web viewer's url with the gRPC server to connect to (``?url=``) and the page's options."""
    return f"http://localhost:{web_port}/?url={quote(grpc_url, safe='')}&{PageServer.page_options}"


def rerun_env() -> dict[str, str]:
    """This process's environment for a Rerun CLI or viewer with analytics off: ``XDG_CONFIG_HOME`` is a new
    folder holding ``rerun/analytics.json`` (Rerun's own format; the user's settings stay as they are)."""
    folder = Path(tempfile.mkdtemp(prefix="asrse3-rerun-"))
    config = folder / "rerun" / "analytics.json"
    config.parent.mkdir()
    config.write_text(
        json.dumps(
            {
                "analytics_enabled": False,
                "analytics_id": "asrse3-analytics-off",
                "metadata": {},
                "config_file_path": str(config),
                "data_dir_path": str(config.parent / "analytics"),
            }
        )  # fmt: skip
    )
    return {**os.environ, "XDG_CONFIG_HOME": str(folder), "TELEMETRY_ENABLED": "false"}


def _free_loopback_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def has_display() -> bool:
    """Whether a desktop viewer could open a window here (an X11 or Wayland display is set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform == "darwin"


def rerun_binary() -> str:
    """The rerun CLI's own executable. The ``rerun`` console script is a Python wrapper that runs it as a child
    (``subprocess.call``), so a signal or the parent-death signal would end the wrapper and orphan the server."""
    import rerun_cli

    binary = Path(rerun_cli.__file__).with_name("rerun.exe" if sys.platform.startswith("win") else "rerun")
    if sys.platform == "darwin" and not binary.exists():
        binary = Path(rerun_cli.__file__).with_name("Rerun.app") / "Contents" / "MacOS" / "Rerun"
    return str(binary)


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when this process dies, even by SIGKILL (Linux prctl)."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG


def _in_use(host: str, port: int) -> bool:
    """Whether another process listens on ``host:port`` (bound as the rerun CLI binds, with SO_REUSEADDR)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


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
    memory: str = "1MiB",
    blueprint: Any = None,
    bind: str = "127.0.0.1",
) -> WebViewer:
    """Serve the run's recording over gRPC and the web viewer next to it on ``bind`` (a ``rerun --serve-web``
    child process, newest data first to a new viewer) and send it ``blueprint`` as the default layout."""
    import rerun as rr

    host = "127.0.0.1" if bind in ("127.0.0.1", "0.0.0.0", "::", "localhost") else bind  # where to reach it
    listen = {"::": "0.0.0.0", "localhost": "127.0.0.1"}.get(bind, bind)  # where it will listen (IPv4 form)
    for port, key in ((grpc_port, "viz.grpc_port"), (web_port, "viz.web_port")):
        if _in_use(listen, port):
            raise UsageError(f"port {port} is in use (another run's viewer?): stop that run or set {key}")
    exe = rerun_binary()
    inner = _free_loopback_port()  # the CLI's own page server; the browser sees it through PageServer
    cmd = [
        exe, "--serve-web", "--bind", bind, "--port", str(grpc_port), "--web-viewer-port", str(inner),
        "--server-memory-limit", memory, "--newest-first",
    ]  # fmt: skip
    env = rerun_env()
    proc = subprocess.Popen(
        cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        env=env, start_new_session=True, preexec_fn=_die_with_parent if sys.platform == "linux" else None,
    )  # fmt: skip
    _wait_listening(proc, host, grpc_port)
    _wait_listening(proc, host, inner)
    try:
        page = PageServer(bind, web_port, f"http://{host}:{inner}", grpc_port)
    except OSError as exc:
        proc.kill()
        raise UsageError(
            f"the web viewer cannot listen on {bind}:{web_port} ({exc}); set viz.web_port"
        ) from None
    grpc_url = f"rerun+http://{host}:{grpc_port}/proxy"
    rec = rr.RecordingStream("asrse3", recording_id=run)
    rec.connect_grpc(grpc_url, default_blueprint=blueprint)
    stop = threading.Event()
    if blueprint is not None:
        threading.Thread(target=_resend_blueprint, args=(rec, blueprint, stop), daemon=True).start()
    local = grpc_url.replace("127.0.0.1", "localhost")
    return WebViewer(grpc_url, page_url(web_port, local), grpc_port, web_port, rec, proc, page, env, stop)


def _resend_blueprint(rec: Any, blueprint: Any, stop: threading.Event) -> None:
    """Every ``BLUEPRINT_SECONDS`` until ``stop``: ``blueprint`` again as the default layout.

    Through one blueprint stream of our own, logged into again each time: ``rec.send_blueprint`` makes a new
    native blueprint stream per call that is never freed (two threads each; 680 threads after 55 minutes),
    and the supervisor's exit then flushed every one of them and did not end. This uses the rerun 0.41
    internals that ``send_blueprint`` itself calls (pinned <0.42 in pyproject.toml)."""
    import rerun_bindings
    from rerun.recording_stream import RecordingStream, get_application_id

    layout = blueprint.to_blueprint()
    stream = RecordingStream._from_native(
        rerun_bindings.new_blueprint(
            application_id=get_application_id(recording=rec),
            make_default=False,
            make_thread_default=False,
            default_enabled=True,
        )
    )
    memory = stream.memory_recording()
    while not stop.wait(BLUEPRINT_SECONDS):
        stream.set_time("blueprint", sequence=0)
        layout._log_to_stream(stream)
        rerun_bindings.send_blueprint(memory.storage, False, True, recording=rec.to_native())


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
        desktop = subprocess.Popen(
            [rerun_binary(), server.grpc_url], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, start_new_session=True, env=server.env,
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
