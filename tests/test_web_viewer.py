"""``--viewer web`` for real: a process serves Rerun's gRPC endpoint and web viewer, a role-like process streams an
actor's step into it through ``common.viz``, and headless Chromium (software GL) opens the page and renders it.

The check is on the rendered pixels: the Q-map's viridis yellow and the chosen bin's red appear only once the
recording's images reached the browser. Needs Debian's ``chromium`` and the ``playwright`` package (dev extra);
skipped without them. The 0.41 web viewer takes ~40 s to render under SwiftShader.
"""

from __future__ import annotations

import base64
import contextlib
import re
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest
from conftest import ROOT, free_port, train_command

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip
YELLOW = np.array([253, 231, 37])  # the top of viridis: the Q-map's maximum and the colour bar's top
RED = np.array([230, 40, 40])  # common.viz.CHOSEN_RGB
LOCAL = {"localhost", "127.0.0.1"}
# Shares of the page in viridis yellow: the old minutes' frame (flat Q-map: the heightmap's edge and the colour
# bar's top) 0.13 %, the live minute's (half the Q-map at its max) 0.35-0.5 %, measured at 1600x900.
DATA_YELLOW, LIVE_YELLOW = 5e-4, 2.5e-3
# Headless Chromium draws with SwiftShader (software GL) here: on the shared 2-core machine (load average 6) the
# first frame with the run's data came 22 s after the page opened; the bound leaves room for a busier machine,
# and the test checks what that frame shows (the live edge, in the run's layout).
FIRST_FRAME_SECONDS = 45.0

SERVER = """
import signal, sys, time
from common.actions import ActionGrid
from common.viz import blueprint
from common.ops.webviewer import serve
viewer = serve("webtest", int(sys.argv[1]), int(sys.argv[2]), "256MiB", blueprint([0], ActionGrid()))
signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # the tests terminate it: close() still runs
print(viewer.grpc_url, flush=True)
print(viewer.page_url, flush=True)
try:
    time.sleep(float(sys.argv[3]))
finally:
    viewer.close()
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


def _start_server(seconds: int) -> tuple[int, int, subprocess.Popen]:
    """A real ``serve()`` in its own process on free ports for ``seconds``; it prints its gRPC and page urls."""
    grpc_port, web_port = free_port(), free_port()
    server = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(SERVER), str(grpc_port), str(web_port), str(seconds)],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    return grpc_port, web_port, server


def _fraction(png: Path, colour: np.ndarray) -> float:
    from PIL import Image

    rgb = np.asarray(Image.open(png).convert("RGB"), np.int16)
    return float((np.abs(rgb - colour).max(axis=-1) <= 12).mean())


@contextlib.contextmanager
def _page(page: str, profile: Path, hosts: set[str], load_s: float = 30.0):
    """Headless Chromium on ``page`` (1600x900, software GL), every request's host added to ``hosts`` and the
    outside ones refused; yields the tab and a CDP session (its screenshot does not wait for the page to go
    idle) once the page has loaded."""
    from playwright.sync_api import sync_playwright

    def log_host(route):  # noqa: ANN001 - playwright Route
        host = urlparse(route.request.url).hostname or ""
        hosts.add(host)
        (route.continue_ if host in LOCAL or not host else route.abort)()

    with sync_playwright() as pw:
        browser = pw.chromium.launch_persistent_context(
            str(profile), executable_path=CHROMIUM, args=FLAGS, headless=True, viewport={"width": 1600, "height": 900}
        )  # fmt: skip
        browser.route("**/*", log_host)
        try:
            tab = browser.pages[0] if browser.pages else browser.new_page()
            tab.goto(page, wait_until="load", timeout=load_s * 1000)
            yield tab, browser.new_cdp_session(tab)
        finally:
            browser.close()


def _screenshot(cdp, shot: Path) -> Path:  # noqa: ANN001 - playwright CDPSession
    shot.write_bytes(base64.b64decode(cdp.send("Page.captureScreenshot")["data"]))
    return shot


@pytest.mark.slow
def test_browser_renders_streamed_recording(tmp_path):
    pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("needs Debian's chromium (apt-get install -y chromium)")
    grpc_port, web_port, server = _start_server(150)
    try:
        grpc_url, page = server.stdout.readline().strip(), server.stdout.readline().strip()
        assert grpc_url.startswith("rerun+http://") and f":{web_port}/?url=" in page, (grpc_url, page)
        role = subprocess.run(
            [sys.executable, "-c", textwrap.dedent(ROLE), grpc_url], cwd=ROOT, timeout=60, capture_output=True
        )
        assert role.returncode == 0, role.stderr.decode()
        shot = tmp_path / "viewer.png"
        hosts: set[str] = set()
        with _page(page, tmp_path / "profile", hosts) as (_, cdp):
            deadline, yellow, red = time.monotonic() + 100.0, 0.0, 0.0
            while time.monotonic() < deadline and not (yellow > 1e-4 and red > 1e-5):
                time.sleep(5.0)
                _screenshot(cdp, shot)
                yellow, red = _fraction(shot, YELLOW), _fraction(shot, RED)
        assert hosts - LOCAL - {""} == set(), f"the page asked outside hosts: {sorted(hosts - LOCAL)}"
        assert yellow > 1e-4, f"no Q-map pixels in the rendered page after 100 s (screenshot {shot})"
        assert red > 1e-5, f"no chosen-bin pixels in the rendered page (screenshot {shot})"
    finally:
        server.terminate()
        server.wait()


STREAM = """
import sys, time
import numpy as np
from common.config import VizConfig
from common.viz import Viz
viz = Viz(VizConfig(enabled=True, connect=sys.argv[1], actors=1), "webtest", "actor", 0)
clock = [time.time() - 120.0]  # two minutes of run before now, logged at once (the CI budget)
viz._now = lambda learner_step=None: viz.rec.set_time("wall_time", timestamp=clock[0])
hm = np.tile(np.linspace(0.0, 0.1, 90, dtype=np.float32), (90, 1))  # yellow only at its right edge
flat = np.zeros((90, 90), np.float32)  # the old minutes' Q-map: one colour, no yellow outside the colour bar
step = np.zeros((90, 90), np.float32)
step[:45] = 1.0  # the live minute's: its top half at the maximum, yellow
ih = np.zeros((1, 24, 24), np.float32)
for i in range(300):  # ~20 MB the server keeps: a replay from the start would show these first
    clock[0] += 0.4
    viz.log_step(hm, ih, [flat, np.arange(8.0)], np.array([80, 80, 3]))
    viz.log_curves({"actors/success_rate": 0.0})
print("live", flush=True)
while True:
    clock[0] = time.time()
    viz.log_step(hm, ih, [step, np.arange(8.0)], np.array([10, 10, 3]))
    viz.log_curves({"actors/success_rate": 1.0})
    viz.rec.flush()
    time.sleep(0.5)
"""


def _watch(page: str, profile: Path, shot: Path, seconds: float) -> tuple[float, str, set[str], float]:
    """Open ``page`` in headless Chromium and screenshot it every 2 s until a Q-map is drawn (the page's
    viridis yellow > ``DATA_YELLOW``) or ``seconds`` pass. Returns that screenshot's yellow share, the page's
    loading text, every host the page asked for (outside ones refused) and the seconds from opening to it."""
    hosts: set[str] = set()
    t0 = time.monotonic()
    with _page(page, profile, hosts, load_s=20.0) as (tab, cdp):
        loading = tab.text_content("#center_text") or ""
        yellow = 0.0
        while time.monotonic() - t0 < seconds and yellow <= DATA_YELLOW:
            time.sleep(2.0)
            yellow = _fraction(_screenshot(cdp, shot), YELLOW)
    return yellow, loading, hosts, time.monotonic() - t0


@pytest.mark.slow
def test_browser_opened_late_starts_at_the_live_edge(tmp_path):
    pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("needs Debian's chromium (apt-get install -y chromium)")
    grpc_port, web_port, server = _start_server(120)
    stream = None
    try:
        grpc_url = server.stdout.readline().strip()
        stream = subprocess.Popen(
            [sys.executable, "-c", textwrap.dedent(STREAM), grpc_url], cwd=ROOT, stdout=subprocess.PIPE, text=True
        )  # fmt: skip
        assert stream.stdout.readline().strip() == "live", "the streaming process died"
        time.sleep(3.0)  # the live minute goes on; the old minutes are in the server's buffer
        shot = Path("/tmp") / f"asrse3-live-viewer-{web_port}.png"
        # the bare address: the page server redirects it to the live page
        page = f"http://localhost:{web_port}/"
        yellow, loading, hosts, took = _watch(page, tmp_path / "profile", shot, FIRST_FRAME_SECONDS)
    finally:
        for proc in (stream, server):
            if proc is not None:
                proc.terminate()
                proc.wait()
    print(f"first frame with data {took:.1f} s after opening the page (yellow {yellow:.4f}; {shot})")
    assert hosts - LOCAL - {""} == set(), f"the page asked outside hosts: {sorted(hosts - LOCAL)}"
    assert "Loading the asrse3 live viewer" in loading, loading
    assert yellow > DATA_YELLOW, f"no Q-map on the page {took:.0f} s after opening it (screenshot {shot})"
    assert yellow > LIVE_YELLOW, (
        f"the page's first Q-map is an old one, not the live edge (screenshot {shot})"
    )


# A browser opened into a real run: how long its time cursor may take to reach the live edge. Measured here
# 2026-12-24 (AMD EPYC, 2 vCPUs, SwiftShader): 60 s in this test's run, 32-51 s in the default 10-minute run.
LIVE_EDGE_SECONDS = 120.0


def _follow(page: str, profile: Path, shot: Path, behind_s: float) -> tuple[list, float, set[str]]:
    """Open ``page`` and read its live state (``window.asrse3_live``, the note's display) every 2 s until the
    time cursor is within ``behind_s`` of the run with a Q-map drawn, or ``LIVE_EDGE_SECONDS`` pass. Returns the
    readings (seconds after opening, state, note display), the last screenshot's yellow share and the hosts."""
    readings, yellow, hosts = [], 0.0, set()
    t0 = time.monotonic()
    with _page(page, profile, hosts) as (tab, cdp):
        while time.monotonic() - t0 < LIVE_EDGE_SECONDS and yellow <= DATA_YELLOW:
            time.sleep(2.0)
            live, note = tab.evaluate("[window.asrse3_live, getComputedStyle(asrse3_wait).display]")
            readings.append((time.monotonic() - t0, live, note))
            if live["lag_s"] is not None and live["lag_s"] <= behind_s:
                yellow = _fraction(_screenshot(cdp, shot), YELLOW)
    return readings, yellow, hosts


@pytest.mark.slow
def test_a_browser_opened_into_a_real_run_reaches_its_live_edge(tmp_path, expert_file):
    """``asrse3 train --viewer web`` for real; a browser opened once self-play runs must follow the run's
    newest data (its time cursor, read from the page, within ``BEHIND_S`` of the run's clock) with a Q-map
    drawn, and hide its "behind the run" note there."""
    pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("needs Debian's chromium (apt-get install -y chromium)")
    from common.ops.webpage import BEHIND_S

    grpc_port, web_port = free_port(), free_port()
    sets = ("learner.pretrain_steps=10", "learner.batch_size=8", "replay.min_size=8", "viz.every=2",
            f"viz.grpc_port={grpc_port}", f"viz.web_port={web_port}")  # fmt: skip
    budget = ("--actors", "1", "--minutes", "6", "--viewer", "web")
    run = subprocess.Popen(
        train_command(tmp_path / "run", expert_file, *budget, sets=sets),
        cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    err: list[str] = []
    reader = threading.Thread(target=lambda: err.extend(run.stderr), daemon=True)
    reader.start()
    shot = tmp_path / "live.png"
    try:
        deadline = time.monotonic() + 240
        while not any("phase=selfplay" in line for line in err):  # a Q-map needs an actor's episode
            assert run.poll() is None and time.monotonic() < deadline, "".join(err[-30:])
            time.sleep(2.0)
        time.sleep(30.0)  # the server holds the run's recent data; the browser comes late
        readings, yellow, hosts = _follow(
            f"http://localhost:{web_port}/", tmp_path / "profile", shot, BEHIND_S
        )
    finally:
        run.send_signal(signal.SIGINT)  # Ctrl-C: every role stops, the run folder stays whole
        code = run.wait(timeout=120)
        reader.join(timeout=10)
    assert readings, "the page never loaded"
    took, live, note = readings[-1]
    print(f"{took:.0f} s after opening: {live}; lags {[(round(t), r['lag_s']) for t, r, _ in readings]}")
    assert code == 130, "".join(err[-30:])  # 128 + SIGINT: stopped by Ctrl-C, summary written
    assert hosts - LOCAL - {""} == set(), f"the page asked outside hosts: {sorted(hosts - LOCAL)}"
    assert live["lag_s"] is not None and live["lag_s"] <= BEHIND_S, (
        f"the viewer's time cursor was {live['lag_s']} s behind the run {took:.0f} s after opening the page"
    )
    assert yellow > DATA_YELLOW, f"at the live edge but no Q-map drawn (screenshot {shot})"
    assert note == "none", "the page still says it is behind the run at the live edge"


def test_page_server_redirects_to_the_live_page_and_blocks_outside_hosts():
    import urllib.request

    grpc_port, web_port, server = _start_server(30)
    try:
        server.stdout.readline()
        page = server.stdout.readline().strip()
        assert page.endswith("&hide_welcome_screen&persist=0"), page
        root = urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10)
        assert root.url == f"http://127.0.0.1:{web_port}" + page.split(f":{web_port}", 1)[1].replace(
            "localhost", "127.0.0.1"
        )
        html = root.read().decode()
        policy = root.headers["Content-Security-Policy"]
        assert f"connect-src 'self' http://*:{grpc_port}" in policy and "default-src 'self'" in policy
        assert "fonts.googleapis" not in html and "Loading the asrse3 live viewer" in html
        assert "on_viewer_event: asrse3_viewer_event" in html and "Connecting to the live run" in html
        served_ms = int(re.search(r"const asrse3_clock_offset_ms = (\d+) - Date.now\(\);", html).group(1))
        assert abs(served_ms / 1000 - time.time()) < 10, "the page carries the run host's clock, in ms"
        wasm = urllib.request.urlopen(f"http://127.0.0.1:{web_port}/re_viewer_bg.wasm", timeout=30)
        assert wasm.headers["Content-Security-Policy"] == policy and wasm.read(4) == b"\0asm"
    finally:
        server.terminate()
        server.wait()


def test_rerun_processes_run_with_analytics_off_and_leave_user_settings_alone(tmp_path):
    import json
    import os

    from common.ops.webviewer import rerun_env

    env = rerun_env()
    try:
        rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
        out = subprocess.run(
            [rerun, "analytics", "config"], env=env, capture_output=True, text=True, timeout=30
        )
        config = json.loads(out.stdout)
        assert config["analytics_enabled"] is False, out.stdout
        assert config["config_file_path"].startswith(env["XDG_CONFIG_HOME"])
        assert env["XDG_CONFIG_HOME"] != os.environ.get("XDG_CONFIG_HOME")
    finally:
        shutil.rmtree(env["XDG_CONFIG_HOME"])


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
    grpc_port, web_port, server = _start_server(30)
    try:
        assert server.stdout.readline().startswith("rerun+http://127.0.0.1:")
        assert _listening(grpc_port) == ["127.0.0.1"] and _listening(web_port) == ["127.0.0.1"], (
            _listening(grpc_port), _listening(web_port),
        )  # fmt: skip
    finally:
        server.terminate()
        server.wait()


def test_a_port_in_use_is_named_before_any_server_starts():
    """A second run's viewer on the first one's ports: the gRPC port used to look ready (the other run's
    server answered) and the error named the CLI's hidden page port instead."""
    from common.errors import UsageError
    from common.ops.webviewer import serve

    for taken in ("grpc", "web"):
        grpc_port, web_port = free_port(), free_port()
        with socket.socket() as other:
            other.bind(("127.0.0.1", grpc_port if taken == "grpc" else web_port))
            other.listen()
            with pytest.raises(UsageError) as err:
                serve("porttest", grpc_port, web_port)
        port, key = (grpc_port, "viz.grpc_port") if taken == "grpc" else (web_port, "viz.web_port")
        assert str(err.value) == f"port {port} is in use (another run's viewer?): stop that run or set {key}"


@pytest.mark.parametrize("how", ["terminate", "kill"])
def test_the_rerun_server_ends_with_its_parent(how):
    """Closing the viewer (SIGTERM) or killing its process (SIGKILL) leaves no rerun server behind: the rerun
    console script is a wrapper that runs the real binary as a child, which used to be orphaned."""
    grpc_port, web_port, server = _start_server(30)
    assert server.stdout.readline().startswith("rerun+http://127.0.0.1:")
    assert _listening(grpc_port) == ["127.0.0.1"]
    getattr(server, how)()
    server.wait()
    deadline = time.monotonic() + 10.0
    while _listening(grpc_port) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _listening(grpc_port), f"a rerun server still listens on {grpc_port} after its parent's {how}"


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


def test_resending_the_layout_does_not_grow_the_supervisors_threads():
    """Each resend of the default layout reaches the run's stream, and the process's thread count stays flat
    over them (``rec.send_blueprint`` added two threads per call, and the 680 of a 55-minute run kept the
    supervisor from exiting)."""
    import threading

    import rerun as rr

    from common.actions import ActionGrid
    from common.ops import webviewer
    from common.viz import blueprint

    def threads() -> int:
        status = Path("/proc/self/status").read_text().splitlines()
        return int(next(x for x in status if x.startswith("Threads:")).split()[1])

    rec = rr.RecordingStream("asrse3", recording_id="threadtest")
    memory = rec.memory_recording()
    layout = blueprint([0], ActionGrid())
    rec.send_blueprint(layout)  # one layout's size, for scale
    rec.flush()
    one = len(memory.drain_as_bytes())
    stop, before = threading.Event(), threads()
    sender = threading.Thread(target=webviewer._resend_blueprint, args=(rec, layout, stop))
    webviewer.BLUEPRINT_SECONDS, seconds = 0.05, webviewer.BLUEPRINT_SECONDS
    try:
        sender.start()
        time.sleep(1.5)
    finally:
        stop.set()
        sender.join()
        webviewer.BLUEPRINT_SECONDS = seconds
    rec.flush()
    sent = len(memory.drain_as_bytes()) / one
    assert sent >= 10, f"about {sent:.1f} layouts sent in 1.5 s at one per 0.05 s"
    assert threads() - before < 4, f"{threads() - before} threads more after about {sent:.0f} layout resends"
