"""``asrse3 router`` stops soon after SIGTERM, also while clients keep sending through it.

zenoh 1.10's session close was seen deadlocking on a transport lock in a router whose clients still pushed
BLOCK traffic (the router of the Slurm test then outlived SIGTERM); the router now bounds its close
(``common.ops.router.ROUTER_CLOSE_SECONDS``) and leaves without it. Real router processes, real Zenoh clients
in another process.
"""

from __future__ import annotations

import select
import signal
import subprocess
import sys
import time

import pytest
from conftest import ROOT, start_cli

from common.ops.router import ROUTER_CLOSE_SECONDS
from common.transport import free_port

GRACE = ROUTER_CLOSE_SECONDS + 5.0  # the bounded close, the 0.5 s stop poll and a busy machine's slack

# One client of the router: "pub" puts 200 kB messages RELIABLE + BLOCK, "sub" takes 50 ms a sample and holds
# a liveliness token. Two of each, as separate processes, keep the router's links congested when it is stopped
# (with them the unbounded close failed 4 and hung 1 of 8 times on a loaded 2-core machine).
CLIENT = r"""
import sys, time
import zenoh
from common.config import TransportConfig
from common.transport import open_session
session = open_session(TransportConfig(mode="client", connect=[sys.argv[1]]))
if sys.argv[2] == "sub":
    session.declare_subscriber("router_test/data", lambda sample: time.sleep(0.05))
    token = session.liveliness().declare_token("router_test/alive")
    print("ready", flush=True)
    while True:
        time.sleep(1)
pub = session.declare_publisher(
    "router_test/data", congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
)
print("ready", flush=True)
while True:
    try:
        pub.put(b"x" * 200_000)
    except zenoh.ZError:
        time.sleep(0.1)
"""


def _first_line(proc: subprocess.Popen, stream, timeout: float = 60.0) -> str:
    """The process's first line on ``stream``, or a test failure (process killed) after ``timeout`` s."""
    if not select.select([stream], [], [], timeout)[0]:
        proc.kill()
        proc.wait()
        pytest.fail(f"no output in {timeout:.0f} s: {proc.args}")
    return stream.readline()


def _start_router() -> tuple[subprocess.Popen, str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_cli("router", "--listen", endpoint, stdout=subprocess.DEVNULL)
    line = _first_line(router, router.stderr)
    if "listening on" not in line:
        router.kill()
        pytest.fail(f"router did not start: {line}{router.communicate()[1]}")
    return router, endpoint


def _stop(router: subprocess.Popen) -> tuple[float, str]:
    """SIGTERM; the seconds until the router exited (exit 0 required) and its log."""
    start = time.monotonic()
    router.send_signal(signal.SIGTERM)
    try:
        router.wait(GRACE)
    except subprocess.TimeoutExpired:
        router.kill()
        router.wait()
        pytest.fail(f"asrse3 router still running {GRACE:.0f} s after SIGTERM")
    took = time.monotonic() - start
    err = router.stderr.read()
    assert router.returncode == 0, f"exit {router.returncode}: {err}"
    return took, err


def test_router_exits_soon_after_sigterm_without_clients():
    for _ in range(3):
        router, _ = _start_router()
        took, err = _stop(router)
        assert "zenoh router stopped (SIGTERM)" in err, err
        assert took < GRACE


@pytest.mark.slow
def test_router_exits_soon_after_sigterm_while_clients_send(tmp_path):
    for trial in range(3):
        router, endpoint = _start_router()
        errs = [tmp_path / f"client-{trial}-{i}.err" for i in range(4)]
        clients = [
            subprocess.Popen(
                [sys.executable, "-c", CLIENT, endpoint, kind],
                stdout=subprocess.PIPE,
                stderr=err.open("w"),
                text=True,
                cwd=ROOT,
            )
            for kind, err in zip(("sub", "sub", "pub", "pub"), errs, strict=True)
        ]
        try:
            for client, err in zip(clients, errs, strict=True):
                assert _first_line(client, client.stdout).strip() == "ready", err.read_text()
            time.sleep(3.0)  # let the links fill up
            took, log = _stop(router)
        finally:
            router.kill()  # a no-op once it exited
            for client in clients:
                client.kill()
                client.wait()
        assert "zenoh router stopped (SIGTERM)" in log or "exiting without it (SIGTERM)" in log, log
        assert took < GRACE
