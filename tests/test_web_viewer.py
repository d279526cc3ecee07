"""``--viewer web`` for real: a process serves Rerun's gRPC endpoint and web viewer, a role-like process streams an
actor's step into it through ``common.viz``, and headless Chromium (software GL) opens the page and renders it.

The check is on the rendered pixels: the Q-map's viridis yellow and the chosen bin's red appear only once the
recording's images reached the browser. Needs Debian's ``chromium`` and the ``playwright`` package (dev extra);
skipped without them. The 0.41 web viewer takes ~40 s to render under SwiftShader.
"""

from __future__ import annotations

import base64
import shutil
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest
from conftest import ROOT, free_port

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip
YELLOW = np.array([253, 231, 37])  # the top of viridis: the Q-map's maximum and the colour bar's top
RED = np.array([230, 40, 40])  # common.viz.CHOSEN_RGB
LOCAL = {"localhost", "127.0.0.1"}

SERVER = """
import sys, time
from common.actions import ActionGrid
from common.viz import blueprint
from common.ops.webviewer import serve
viewer = serve("webtest", int(sys.argv[1]), int(sys.argv[2]), "256MiB", blueprint([0], ActionGrid()))
print(viewer.grpc_url, flush=True)
print(viewer.page_url, flush=True)
time.sleep(float(sys.argv[3]))
"""

ROLE = """
import sys
import numpy as np
from common.config import VizConfig
from common.viz import Viz
viz = Viz(VizConfig(enabled=True, connect=sys.argv[1], actors=1), "webtest", "actor", 0)
rng = np.random.default_rng(0)
hm = (rng.random((90, 90)) * 0.1).astype(np.float32)
q1 = np.add.outer(np.arange(90.0), np.arange(90.0)).astype(np.float32)
for _ in range(3):
    viz.log_step(hm, np.zeros((1, 24, 24), np.float32), [q1, rng.random(8)], np.array([80, 80, 3]))
    viz.log_curves({"actors/success_rate": 0.5, "actors/episode_length": 2.0})
viz.close()
"""


def _fraction(png: Path, colour: np.ndarray) -> float:
    from PIL import Image

    rgb = np.asarray(Image.open(png).convert("RGB"), np.int16)
    return float((np.abs(rgb - colour).max(axis=-1) <= 12).mean())


@pytest.mark.slow
def test_browser_renders_streamed_recording(tmp_path):
    playwright = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("needs Debian's chromium (apt-get install -y chromium)")
    grpc_port, web_port = free_port(), free_port()
    server = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(SERVER), str(grpc_port), str(web_port), "150"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        grpc_url, page = server.stdout.readline().strip(), server.stdout.readline().strip()
        assert grpc_url.startswith("rerun+http://") and f":{web_port}/?url=" in page, (grpc_url, page)
        role = subprocess.run(
            [sys.executable, "-c", textwrap.dedent(ROLE), grpc_url], cwd=ROOT, timeout=60, capture_output=True
        )
        assert role.returncode == 0, role.stderr.decode()
        shot = tmp_path / "viewer.png"
        with playwright.sync_playwright() as pw:
            browser = pw.chromium.launch_persistent_context(
                str(tmp_path / "profile"), executable_path=CHROMIUM, args=FLAGS, headless=True,
                viewport={"width": 1600, "height": 900},
            )  # fmt: skip
            hosts: set[str] = set()

            def log_host(route):  # noqa: ANN001 - playwright Route: every request, outside ones refused
                host = urlparse(route.request.url).hostname or ""
                hosts.add(host)
                (route.continue_ if host in LOCAL or not host else route.abort)()

            browser.route("**/*", log_host)
            try:
                tab = browser.pages[0] if browser.pages else browser.new_page()
                tab.goto(page, wait_until="load", timeout=30_000)
                cdp = browser.new_cdp_session(tab)  # its screenshot does not wait for the page to go idle
                deadline, yellow, red = time.monotonic() + 100.0, 0.0, 0.0
                while time.monotonic() < deadline and not (yellow > 1e-4 and red > 1e-5):
                    time.sleep(5.0)
                    shot.write_bytes(base64.b64decode(cdp.send("Page.captureScreenshot")["data"]))
                    yellow, red = _fraction(shot, YELLOW), _fraction(shot, RED)
            finally:
                browser.close()
        assert hosts - LOCAL - {""} == set(), f"the page asked outside hosts: {sorted(hosts - LOCAL)}"
        assert yellow > 1e-4, f"no Q-map pixels in the rendered page after 100 s (screenshot {shot})"
        assert red > 1e-5, f"no chosen-bin pixels in the rendered page (screenshot {shot})"
    finally:
        server.kill()
        server.wait()


def _listening(port: int) -> list[str]:
    """The local addresses of the TCP sockets listening on ``port`` (from /proc/net/tcp and tcp6)."""
    found = []
    for name in ("tcp", "tcp6"):
        path = Path(f"/proc/net/{name}")
        for line in path.read_text().splitlines()[1:] if path.is_file() else []:
            local, state = line.split()[1], line.split()[3]
            addr, hex_port = local.split(":")
            if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                ip = socket.inet_ntop(socket.AF_INET, bytes.fromhex(addr)[::-1]) if len(addr) == 8 else addr
                found.append(ip)
    return found


def test_viewer_ports_listen_on_loopback_only():
    grpc_port, web_port = free_port(), free_port()
    server = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(SERVER), str(grpc_port), str(web_port), "30"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert server.stdout.readline().startswith("rerun+http://127.0.0.1:")
        assert _listening(grpc_port) == ["127.0.0.1"] and _listening(web_port) == ["127.0.0.1"], (
            _listening(grpc_port), _listening(web_port),
        )  # fmt: skip
    finally:
        server.kill()
        server.wait()


FALLBACK = """
import sys
from common.config import load_config
from common.ops.webviewer import start_viewer
cfg = load_config(None, [f"viz.grpc_port={sys.argv[1]}", f"viz.web_port={sys.argv[2]}"])
viewer = start_viewer(cfg, sys.argv[3])
print(cfg.viz.enabled, cfg.viz.connect, flush=True)
viewer.close()
"""


@pytest.mark.parametrize("mode", ["auto", "desktop"])
def test_viewer_without_a_display_serves_the_web_viewer_with_a_note(mode):
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    grpc_port, web_port = free_port(), free_port()
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(FALLBACK), str(grpc_port), str(web_port), mode],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    notes = [line for line in out.stderr.splitlines() if line.startswith("asrse3 train:")]
    assert notes == ["asrse3 train: no display here (DISPLAY is unset), so serving the web viewer"]
    assert (
        f"open http://localhost:{web_port}/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A{grpc_port}%2Fproxy"
        in out.stderr
    )
    assert f"ssh -N -L {web_port}:localhost:{web_port} -L {grpc_port}:localhost:{grpc_port}" in out.stderr
    assert out.stdout.split() == ["True", f"rerun+http://127.0.0.1:{grpc_port}/proxy"]


def test_rerun_save_defaults_to_the_run_folder(tmp_path):
    from common.config import load_config
    from common.ops.webviewer import prepare_viz

    cfg = load_config(None, ["run.name=r1"])
    assert prepare_viz(cfg, tmp_path / "recordings", None, "") is None
    assert cfg.viz.enabled and cfg.viz.save == str(tmp_path / "recordings" / "r1.rrd")
    cfg = load_config(None, [])
    prepare_viz(cfg, tmp_path / "recordings", None, None)
    assert not cfg.viz.enabled and cfg.viz.save == ""
    cfg = load_config(None, [])
    prepare_viz(cfg, tmp_path / "recordings", None, "elsewhere/x.rrd")
    assert cfg.viz.save == str(Path("elsewhere/x.rrd").resolve())
