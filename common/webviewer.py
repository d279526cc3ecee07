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
import sys
from dataclasses import dataclass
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
