"""``--viewer web``: this process serves Rerun's gRPC endpoint and the web viewer, and every role streams to it.

A headless host (a cluster's learner node, a machine without a display) cannot show the desktop viewer, so the
process that lives as long as the run (``asrse3 train``'s supervisor, or ``asrse3 metrics``) serves:

- a gRPC server (``viz.grpc_port``, default 9876) that the roles' ``connect_grpc`` streams into; it buffers up
  to ``viz.server_memory`` of data so that a browser opened late still gets the run so far;
- the web viewer (``viz.web_port``, default 9090), a static page that connects to that server.

``serve`` returns the urls and prints where to point a browser, with the SSH tunnel for a remote host. Nothing
waits on a browser: the servers stop with the process.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote


@dataclass
class WebViewer:
    """The served endpoints: ``grpc_url`` for the roles' ``viz.connect``, ``page_url`` for a browser."""

    grpc_url: str
    page_url: str
    grpc_port: int
    web_port: int
    rec: Any  # the rerun.RecordingStream the gRPC server belongs to (the server lives as long as it does)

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


def serve(
    run: str, grpc_port: int = 9876, web_port: int = 9090, memory: str = "1GiB", blueprint: Any = None
) -> WebViewer:
    """Serve the run's recording over gRPC and the web viewer next to it, from this process."""
    import rerun as rr

    rec = rr.RecordingStream("asrse3", recording_id=run)
    grpc_url = rec.serve_grpc(grpc_port=grpc_port, server_memory_limit=memory, default_blueprint=blueprint)
    rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=grpc_url)
    local = grpc_url.replace("127.0.0.1", "localhost")
    return WebViewer(grpc_url, page_url(web_port, local), grpc_port, web_port, rec)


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
        self.server.rec.disconnect()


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
    server = serve(cfg.run.name, v.grpc_port, v.web_port, v.server_memory, blueprint)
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
