"""The web viewer's page, served from this process in front of the ``rerun`` CLI's own page server.

Rerun 0.41's web viewer reaches outside hosts on every open, and none of it can be switched off from the
server or the url: the page links Google Fonts, and the .wasm sends analytics to ``tel.rerun.io``, asks
``api.github.com`` for a newer release and loads the welcome screen's examples from ``app.rerun.io``
(``rerun analytics disable`` and ``notebook=1`` leave the browser's analytics on). So ``PageServer`` listens on
``viz.web_port`` and forwards every request to the CLI's page server (on a loopback port of its own), with:

- a Content-Security-Policy header on every reply that lets the page fetch only from its own origin and
  the gRPC port (``connect-src 'self' http://*:<grpc port>``): the browser refuses every other host;
- ``index.html`` without the font links (the text falls back to the browser's sans-serif; the viewer
  draws with the fonts inside its .wasm), with a loading text while the .wasm loads, and a "connecting to
  the live run" note over the started viewer until its first event (``on_viewer_event``: a recording
  opened), where Rerun would show its welcome page, and then "the viewer is N s behind the run" while its
  time cursor follows the run more than ``BEHIND_S`` behind it (a late browser on a slow machine takes in
  the server's recent data before it reaches the live edge);
- ``/`` without ``?url=`` redirected to the page with the run's gRPC url, the welcome screen hidden and the
  browser's stored viewer state off (``persist=0``: a state saved by an earlier visit, such as a paused
  time cursor, would keep a new visit away from the live edge).
"""

from __future__ import annotations

import http.server
import re
import shutil
import threading
import time
import urllib.error
import urllib.request
from urllib.parse import quote

LOADING = (
    '<p class="strong">Loading the asrse3 live viewer…</p>'
    '<p class="subdued">it opens at the newest data of the run</p>'
    '<p class="subdued" id="status"></p>'
)
# Over the started viewer until its first event (a recording opened: the run's data is arriving), then
# whenever its time cursor is more than BEHIND_S behind the run's clock while it follows the run (the
# viewer stops at the moment it connected while it takes in the server's recent data). The cursor comes from
# the viewer's time_update events (the wall_time timeline, in ns since the epoch); the run's clock is the
# page server's, sent with the page, so a browser whose clock is off still reads the lag right. A paused
# cursor or another timeline is the user's choice: no note. ``window.asrse3_live`` holds the cursor and lag.
BEHIND_S = 10
WAITING = """
    <div id="asrse3_wait" style="display:none; position:absolute; top:40%; left:50%; z-index:10;
      transform:translate(-50%,-50%); background:#141414e6; padding:1rem 2rem; border-radius:8px;
      pointer-events:none; text-align:center">
      <p class="strong" id="asrse3_wait_title">Connecting to the live run…</p>
      <p class="subdued" id="asrse3_wait_text">waiting for its data; the viewer starts at the newest and follows it</p>
    </div>
    <script>
      const asrse3_clock_offset_ms = ASRSE3_SERVER_MS - Date.now();
      window.asrse3_live = {cursor_ms: null, lag_s: null, following: true, timeline: "wall_time"};
      function asrse3_viewer_event(event_json) {
        const ev = JSON.parse(event_json), live = window.asrse3_live;
        if (ev.type === "timeline_change") live.timeline = ev.timeline;
        if (ev.type === "pause" || ev.type === "play") live.following = ev.type === "play";
        if ((ev.type === "time_update" || ev.type === "timeline_change") && live.timeline === "wall_time") {
          live.cursor_ms = ev.time / 1e6;
        }
        asrse3_show_lag();
      }
      function asrse3_show_lag() {  // on each event, and each second: a viewer busy taking in data sends none
        const live = window.asrse3_live, wait = document.getElementById("asrse3_wait");
        if (live.cursor_ms === null) { wait.style.display = "none"; return; }
        live.lag_s = (Date.now() + asrse3_clock_offset_ms - live.cursor_ms) / 1000;
        if (live.lag_s <= BEHIND_S || !live.following || live.timeline !== "wall_time") {
          wait.style.display = "none";
          return;
        }
        document.getElementById("asrse3_wait_title").textContent =
          "The viewer is " + Math.round(live.lag_s) + " s behind the run";
        document.getElementById("asrse3_wait_text").textContent =
          "it is taking in the run's recent data and follows the newest as fast as this browser draws";
        wait.style.top = "8%";
        wait.style.display = "block";
      }
      setInterval(() => { if (window.asrse3_live.cursor_ms !== null) asrse3_show_lag(); }, 1000);
    </script>
""".replace("BEHIND_S", str(BEHIND_S))
FORWARDED = ("content-type", "rerun-final-length", "content-encoding", "cache-control", "last-modified")


def csp(grpc_port: int) -> str:
    """The policy: this origin and the gRPC port on any host (the page may be reached through a tunnel or
    by host name); wasm compiles; the page's inline scripts and styles run; nothing else."""
    return (
        "default-src 'self'; script-src 'self' 'unsafe-inline' 'wasm-unsafe-eval'; "
        "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; font-src 'self' data:; "
        f"worker-src 'self' blob:; connect-src 'self' http://*:{grpc_port}"
    )


def patch_index(html: str) -> str:
    """Rerun's ``index.html`` without links to outside hosts and with the run's loading text."""
    html = re.sub(r"\s*<link\b[^>]*https?://fonts\.[^>]*>", "", html)  # [^>] spans lines
    loading = re.compile(r'(getElementById\("center_text"\)\.innerHTML = `).*?(`;)', re.S)
    html = loading.sub(lambda m: m.group(1) + LOADING + m.group(2), html, count=1)
    html = html.replace('<canvas id="the_canvas_id"', WAITING + '    <canvas id="the_canvas_id"', 1)
    html = html.replace(
        "const options = {", "const options = {\n          on_viewer_event: asrse3_viewer_event,", 1
    )
    shown = 'document.getElementById("asrse3_wait").style.display = "block";'
    return html.replace("show_canvas();\n", f"show_canvas();\n        {shown}\n", 1)


class _Handler(http.server.BaseHTTPRequestHandler):
    server: PageServer

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - the base class's name
        """Silent: a browser's requests are no news for the run's console."""

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        """``/`` without a url: a redirect to the live page; ``index.html`` patched; the rest forwarded."""
        srv = self.server
        path = self.path
        if path == "/" or (path.startswith("/?") and "url=" not in path):
            host = (self.headers.get("Host") or "localhost").rsplit(":", 1)[0]
            grpc = f"rerun+http://{host}:{srv.grpc_port}/proxy"
            self.send_response(302)
            self.send_header("Location", f"/?url={quote(grpc, safe='')}&{srv.page_options}")
            self.end_headers()
            return
        if path.startswith("/?") or path.startswith("/index.html"):
            body = srv.index().replace("ASRSE3_SERVER_MS", str(int(time.time() * 1000))).encode()
            self._head(200, {"content-type": "text/html; charset=utf-8"}, len(body))
            self.wfile.write(body)
            return
        try:
            upstream = urllib.request.urlopen(f"{srv.upstream}{path}", timeout=30)
        except urllib.error.HTTPError as exc:
            upstream = exc
        with upstream:
            self._head(upstream.status, {k: v for k, v in upstream.headers.items() if k.lower() in FORWARDED})
            shutil.copyfileobj(upstream, self.wfile, 1 << 20)

    def _head(self, status: int, headers: dict[str, str], length: int | None = None) -> None:
        self.send_response(status)
        for k, v in headers.items():
            self.send_header(k, v)
        if length is not None:
            self.send_header("Content-Length", str(length))
        self.send_header("Content-Security-Policy", self.server.policy)
        self.end_headers()


class PageServer(http.server.ThreadingHTTPServer):
    """The page on ``bind:port`` in daemon threads, forwarding to ``upstream`` (``http://127.0.0.1:P``)."""

    daemon_threads = True
    page_options = "hide_welcome_screen&persist=0"  # the viewer's own url options (index.html reads them)

    def __init__(self, bind: str, port: int, upstream: str, grpc_port: int) -> None:
        super().__init__((bind, port), _Handler)
        self.upstream, self.grpc_port, self.policy = upstream, grpc_port, csp(grpc_port)
        self._index: str | None = None
        self._thread = threading.Thread(target=self.serve_forever, name="web-viewer-page", daemon=True)
        self._thread.start()

    def index(self) -> str:
        """The patched ``index.html``, read from the CLI's server once."""
        if self._index is None:
            with urllib.request.urlopen(f"{self.upstream}/index.html", timeout=30) as r:
                self._index = patch_index(r.read().decode())
        return self._index

    def close(self) -> None:
        """Stop serving and release the port."""
        self.shutdown()
        self.server_close()
