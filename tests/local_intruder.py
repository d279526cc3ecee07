"""Another local user against a one-host run (tests/test_threats.py): ``python tests/local_intruder.py RUN_DIR``.

Started as root only so the interpreter and zenoh (under root's home) can be loaded; it then becomes uid/gid
65534 (nobody) for good, before it touches the run, and prints one JSON line of what it got: the run
secret (``secret``: readable or not), ``weights`` and ``sample`` messages received, and whether it could put
``control`` (a put always "succeeds" locally; the test checks whether the run stopped)."""

from __future__ import annotations

import json
import os
import sys
import threading  # noqa: F401 - zenoh's callbacks import it: loaded while the interpreter can
import time
from pathlib import Path

import yaml
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common.wire import encode_control  # noqa: E402 - the repository root is on the path from here

NOBODY = 65534


def main(run_dir: str) -> int:
    """Drop to nobody, then try to read the run's secret, its weights and a sample, and stop it."""
    os.setgroups([])
    os.setgid(NOBODY)
    os.setuid(NOBODY)
    run = yaml.safe_load((Path(run_dir) / "config.yaml").read_text())["run"]["name"]  # world-readable
    endpoint = (Path(run_dir) / "zenoh_endpoint").read_text().strip()
    try:
        (Path(run_dir) / "secret" / "zenoh-users").read_text()
        secret = "read"
    except OSError as exc:
        secret = type(exc).__name__
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    got = {"weights": 0, "sample": 0}
    session.declare_subscriber(
        f"asrse3/{run}/weights", lambda _: got.__setitem__("weights", got["weights"] + 1)
    )
    time.sleep(2.0)
    for reply in session.get(f"asrse3/{run}/sample", timeout=2.0):
        got["sample"] += reply.ok is not None
    for _ in range(5):
        session.put(f"asrse3/{run}/control", encode_control("stop"))
        time.sleep(0.1)
    session.close()
    print(json.dumps({"uid": os.getuid(), "secret": secret, **got}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
