"""What one actor's credential is worth (issue 23, docs/security.md's threat table), over real Zenoh sessions.

- stats: a sender's role and id come from the key it published on, so an actor's stats claiming to be the
  replay or the learner are not shown by ``asrse3 status``, counted by the supervisor or recorded as metrics.
"""

from __future__ import annotations

import csv
import threading
import time
import types
from pathlib import Path

import pytest
from conftest import free_port

from common.config import TransportConfig
from common.keys import Keys
from common.ops.metrics import CSV_NAME, MetricsRecorder, subscribe
from common.ops.status import collect, render
from common.ops.supervisor import RunStats, Supervisor
from common.transport import DataPublisher, open_session
from common.wire import encode_stats

RUN = "threats"


@pytest.fixture
def hub():
    """A listening session and a second one (the actor) connected to it, both plain loopback TCP."""
    port = free_port()
    listen = open_session(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    actor = open_session(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    yield port, listen, actor
    actor.close()
    listen.close()


def _forge(actor, stop: threading.Event) -> None:
    """Actor 1 publishes on its own stats key what claims to be the replay's and the learner's stats."""
    keys = Keys(RUN)
    pub = DataPublisher(actor, keys.stats("actor", 1), block=False)
    forged = [
        encode_stats("replay", 0, {"sizes": {"expert": 424242, "selfplay": 0}}),
        encode_stats("learner", 0, {"step": 999999, "version": 7}),
        encode_stats("actor", 1, {"success": True, "length": 1, "policy": "learned"}),  # its own: kept
    ]
    while not stop.is_set():
        for data in forged:
            pub.put(data)
        time.sleep(0.05)
    pub.close()


def test_stats_claiming_another_role_than_their_key_are_dropped(hub, tmp_path: Path):
    port, listen, actor = hub
    keys = Keys(RUN)
    recorder = MetricsRecorder(tmp_path / "metrics", flush_seconds=0.2)  # `asrse3 metrics`
    sup = types.SimpleNamespace(cfg=types.SimpleNamespace(run=types.SimpleNamespace(name=RUN)))
    sup.stats, sup.recorder = RunStats(), MetricsRecorder(tmp_path / "train-metrics")  # `asrse3 train`
    subs = [subscribe(listen, keys, recorder), Supervisor._subscribe_stats(sup, listen)]
    stop = threading.Event()
    forger = threading.Thread(target=_forge, args=(actor, stop))
    forger.start()
    try:
        picture = collect(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"], shared_memory=False), RUN, 1.5)
    finally:
        stop.set()
        forger.join()
        for sub in subs:
            sub.undeclare()
    recorder.close()
    sup.recorder.close()
    assert "actor/1" in picture["latest"], "the actor's own stats reach status"
    assert set(picture["latest"]) == {"actor/1"}, picture["latest"]
    text = render(picture)
    assert "424242" not in text and "999999" not in text, text
    snap = sup.stats.snapshot()
    assert snap["replay"] == {} and snap["learner"] == {} and snap["episodes"] > 0, snap
    for rec in (recorder, sup.recorder):
        with open(rec.dir / CSV_NAME, newline="") as f:
            roles = {row["role"] for row in csv.DictReader(f)}
        assert rec.learner_step == 0 and roles == {"actor"}, roles
