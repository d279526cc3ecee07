"""What one actor's credential is worth (issue 23, docs/security.md's threat table), over real Zenoh sessions.

- stats: a sender's role and id come from the key it published on, so an actor's stats claiming to be the
  replay or the learner are not shown by ``asrse3 status``, counted by the supervisor or recorded as metrics;
- the replay (``replay.senders``): expert rows only from the ids ``replay.expert_actors`` lists, no
  incarnation far ahead of the clock (which would lock the id out), no policy version above the learner's
  newest (nor such an episode in ``episodes.csv``), and one flooding actor cannot hold an honest one;
- the secure profile's ACL lets actors read the replay's episode count (the ε schedule) and the replay the
  learner's stats (the version bound);
- the one-host default (``asrse3 train``): another Unix user (uid 65534, tests/local_intruder.py) can read
  neither the run secret, the weights nor a sample, and its control ``stop`` does not stop the run.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import ROOT, episode, free_port

from actor.outbox import TransitionSender
from common.config import SecurityConfig, TransportConfig, load_config
from common.episodes import read_episodes
from common.flow import FlowGate
from common.keys import Keys
from common.ops.certs import certs_main
from common.ops.metrics import CSV_NAME, MetricsRecorder, subscribe
from common.ops.status import collect, render
from common.ops.supervisor import RunStats, Supervisor, _open_hub, prepare_run
from common.rundir import RunDir
from common.security import run_secret_path
from common.transport import DataPublisher, open_session
from common.wire import EpisodeOutcome, WireSpec, encode_stats, encode_transition
from learner.batches import request_batch
from replay.senders import expert_ids
from replay.service import ReplayService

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


def _replay(tmp_path: Path, *sets: str) -> ReplayService:
    cfg = load_config(None, [f"run.name=threats-{os.getpid()}", "transport.shared_memory=false", *sets])
    return ReplayService(cfg, session=None, run_dir=RunDir(tmp_path))


def _messages(actor: str, n: int, *, expert: bool = False, incarnation: int = 1, version: int = 0) -> list:
    """One ``n``-step episode of ``actor`` as wire messages, its last one carrying a successful outcome."""
    steps = episode(np.random.default_rng(0), n, expert=expert)
    return [
        encode_transition(
            tr,
            actor=actor,
            incarnation=incarnation,
            episode=0,
            t=i,
            seq=i,
            policy_version=version,
            outcome=EpisodeOutcome(True, "", version) if i == n - 1 and not expert else None,
        )
        for i, tr in enumerate(steps)
    ]


def test_expert_rows_only_from_the_ids_the_operator_lists(tmp_path: Path):
    assert expert_ids("auto", secure=True) == frozenset() and expert_ids("auto", secure=False) is None
    replay = _replay(tmp_path, "replay.expert_actors=7,9")
    try:
        forged = replay.ingest([(replay.keys.transitions("1"), m) for m in _messages("1", 20, expert=True)])
        listed = replay.ingest([(replay.keys.transitions("7"), m) for m in _messages("7", 20, expert=True)])
    finally:
        replay.close()
    assert replay.storage.sizes()["expert"] == 20 and replay.rejected["expert_not_allowed"] == 20
    assert not forged.acks and "may not send expert rows" in next(iter(forged.refused.values()))
    assert sum(len(s) for s in listed.acks.values()) == 20


def test_an_incarnation_far_ahead_of_the_clock_cannot_lock_an_id_out(tmp_path: Path):
    replay = _replay(tmp_path)
    now = int(time.time() * 1000)
    try:
        locked = replay.ingest(
            [(replay.keys.transitions("1"), m) for m in _messages("1", 3, incarnation=2**53 - 1)]
        )
        honest = replay.ingest(
            [(replay.keys.transitions("1"), m) for m in _messages("1", 3, incarnation=now)]
        )
    finally:
        replay.close()
    assert not locked.acks and replay.rejected["incarnation_ahead"] == 3
    (reason,) = set(locked.refused.values())
    assert "ahead of the replay's clock" in reason and "\n" not in reason
    assert sum(len(s) for s in honest.acks.values()) == 3 and replay.storage.sizes()["selfplay"] == 3


def test_a_policy_version_above_the_learners_is_not_stored_nor_recorded(tmp_path: Path):
    replay = _replay(tmp_path)
    run_dir = RunDir(tmp_path)
    learner = DataPublisher(replay.session, replay.keys.stats("learner", 0), block=True)
    try:
        early = replay.ingest([(replay.keys.transitions("1"), m) for m in _messages("1", 3, version=10**12)])
        assert not early.acks and not early.refused, "deferred until the learner is heard"
        deadline = time.monotonic() + 10.0
        while replay.senders.learner_version is None and time.monotonic() < deadline:
            learner.put(encode_stats("learner", 0, {"step": 40, "version": 5}))
            replay._poll_learner()
            time.sleep(0.05)
        forged = replay.ingest([(replay.keys.transitions("1"), m) for m in _messages("1", 3, version=10**12)])
        honest = replay.ingest([(replay.keys.transitions("2"), m) for m in _messages("2", 3, version=5)])
        # weights published faster than the learner's once-a-second report: deferred until it catches up
        fast = replay.ingest([(replay.keys.transitions("3"), m) for m in _messages("3", 1, version=30)])
        assert not fast.acks and not fast.refused
        replay.senders.learner_reported(20)
        caught_up = replay.ingest([(replay.keys.transitions("3"), m) for m in _messages("3", 1, version=30)])
        assert sum(len(s) for s in caught_up.acks.values()) == 1
    finally:
        learner.close()
        replay.close()
    assert replay.senders.learner_version == 20
    assert not forged.acks and "above the learner's newest version 5" in next(iter(forged.refused.values()))
    assert sum(len(s) for s in honest.acks.values()) == 3
    assert replay.rejected["policy_version_unverified"] == 4 and replay.rejected["policy_version_ahead"] == 3
    assert read_episodes(run_dir.episodes)["policy_version"].tolist() == [5, 30]


def _honest(session, keys: Keys, stop: threading.Event, acked: list[int]) -> None:
    """A self-play actor: one transition every 0.1 s while the replay's flow says go."""
    sender = TransitionSender(session, keys, "0", 1, outbox_size=64, resend_seconds=0.5)
    gate = FlowGate(session, keys, "0")
    steps = episode(np.random.default_rng(1), 10)
    for i in range(400):
        gate.wait(stop)
        if stop.is_set():
            break
        sender.send(steps[i % 10], episode=i // 10, t=i % 10)
        acked.append(sender.outbox.acked)
        time.sleep(0.1)
    gate.close()
    sender.close()


def _flood(session, keys: Keys, stop: threading.Event) -> None:
    """Actor 9 ignores flow control and sends new transitions as fast as it can."""
    pub = DataPublisher(session, keys.transitions("9"), block=False)
    (tr,) = episode(np.random.default_rng(2), 1)
    seq = 0
    while not stop.is_set():
        pub.put(encode_transition(tr, actor="9", incarnation=1, episode=seq, t=0, seq=seq))
        seq += 1
    pub.close()


def _learner(session, keys: Keys, stop: threading.Event) -> None:
    """A learner that asks up to 20 self-play batches of 32 a second (about 100 inserts/s at 6.4 per insert)."""
    spec = WireSpec.from_config(load_config(None))
    while not stop.is_set():
        request_batch(session, keys, spec, 32, "selfplay", timeout=2.0)
        time.sleep(0.05)


def test_one_flooding_actor_does_not_hold_an_honest_one(tmp_path: Path):
    port = free_port()
    replay = _replay(tmp_path, f"transport.listen=[tcp/127.0.0.1:{port}]")
    runner = threading.Thread(target=replay.run)
    runner.start()
    sessions = [
        open_session(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"], shared_memory=False)) for _ in "hfl"
    ]
    keys, stop, flood_stop, acked = replay.keys, threading.Event(), threading.Event(), []
    threads = [
        threading.Thread(target=_honest, args=(sessions[0], keys, stop, acked)),
        threading.Thread(target=_flood, args=(sessions[1], keys, flood_stop)),
        threading.Thread(target=_learner, args=(sessions[2], keys, stop)),
    ]
    try:
        threads[0].start()
        threads[2].start()
        time.sleep(6.0)  # past min_size and FAIR_WINDOW_S: the honest actor is established at its pace
        before = acked[-1]
        threads[1].start()
        time.sleep(6.0)
        during = acked[-1] - before
    finally:
        flood_stop.set()
        stop.set()
        for t in threads:
            if t.is_alive() or t.ident is not None:
                t.join()
        for s in sessions:
            s.close()
        replay.stop.request()
        runner.join()
    assert before > 20, f"the honest actor made {before} steps before the flood"
    assert during >= 30, f"the honest actor got {during} transitions acknowledged in 6 s of flood (60 unheld)"
    assert replay.rejected["over_fair_share"] > 0, dict(replay.rejected)


@pytest.fixture(scope="module")
def secure_router(tmp_path_factory):
    """A real secure router (TLS, usrpwd, the default-deny ACL) for actors 0 and 1."""
    out, port = tmp_path_factory.mktemp("secure"), free_port()
    assert (
        certs_main(["--out", str(out), "--actors", "2", "--run", RUN, "--listen", f"tls/127.0.0.1:{port}"])
        == 0
    )
    router = zenoh.open(zenoh.Config.from_file(str(out / "router.json5")))
    yield out, port
    router.close()


def _secure(out: Path, port: int, user: str) -> zenoh.Session:
    sec = SecurityConfig(enabled=True, dir=str(out), user=user)
    return open_session(TransportConfig(mode="client", connect=[f"tls/localhost:{port}"], security=sec))


def test_the_acl_lets_actors_read_the_episode_count_and_the_replay_the_learners_version(secure_router):
    out, port = secure_router
    keys = Keys(RUN)
    s = {u: _secure(out, port, u) for u in ("replay", "learner", "actor-0")}
    got: dict[str, list[str]] = {"actor": [], "replay": []}
    try:
        s["actor-0"].declare_subscriber(
            keys.stats("replay", 0), lambda x: got["actor"].append(str(x.key_expr))
        )
        s["replay"].declare_subscriber(
            keys.stats("learner", 0), lambda x: got["replay"].append(str(x.key_expr))
        )
        time.sleep(1.0)
        deadline = time.monotonic() + 5.0
        while not (got["actor"] and got["replay"]) and time.monotonic() < deadline:
            s["replay"].put(keys.stats("replay", 0), encode_stats("replay", 0, {"episodes": 3}))
            s["learner"].put(keys.stats("learner", 0), encode_stats("learner", 0, {"version": 4}))
            s["actor-0"].put(keys.stats("learner", 0), b"forged")  # refused by the router
            time.sleep(0.1)
    finally:
        for session in s.values():
            session.close()
    assert got["actor"] and set(got["actor"]) == {keys.stats("replay", 0)}, (
        "the ε schedule's count reaches actors"
    )
    assert got["replay"] and set(got["replay"]) == {keys.stats("learner", 0)}


def _intrude(run_dir: Path) -> dict:
    """tests/local_intruder.py against ``run_dir`` as uid 65534: what it read and got."""
    out = subprocess.run(
        [sys.executable, str(ROOT / "tests" / "local_intruder.py"), str(run_dir)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _broadcast(session, keys: Keys, stop: threading.Event) -> None:
    """Weights as the learner puts them (a stand-in payload: the intruder must not see any)."""
    pub = DataPublisher(session, keys.weights, block=False)
    while not stop.wait(0.1):
        pub.put(b"weights")
    pub.close()


@pytest.mark.skipif(os.geteuid() != 0, reason="becoming another Unix user (uid 65534) needs root")
def test_another_local_user_can_neither_read_nor_command_a_one_host_run():
    base = Path(tempfile.mkdtemp(prefix="asrse3-local-"))
    os.chmod(base, 0o755)  # a run folder others may list, as under a shared runs/
    run_dir, port = RunDir(base / "run"), free_port()
    cfg = load_config(None, [f"run.name=local{port}", f"run.out_dir={base}", "transport.shared_memory=false"])
    prepare_run(cfg, run_dir, port)  # what `asrse3 train` (and so deploy/launch_local.sh) does
    hub = _open_hub(cfg, port, str(run_secret_path(run_dir.root)))
    replay = ReplayService(load_config(run_dir.config), run_dir=run_dir)
    runner = threading.Thread(target=replay.run)
    stop = threading.Event()
    learner = threading.Thread(target=_broadcast, args=(hub, replay.keys, stop))
    runner.start()
    learner.start()
    try:
        owner = open_session(load_config(run_dir.config).transport)  # the run's own user, e.g. asrse3 status
        seen: list = []
        owner.declare_subscriber(replay.keys.weights, seen.append)
        got = _intrude(run_dir.root)
        owned = [r for r in owner.get(replay.keys.sample, timeout=5.0) if r.ok is not None]
        owner.close()
        alive = not replay.stop.is_set()
    finally:
        stop.set()
        learner.join()
        replay.stop.request()
        runner.join()
        hub.close()
    assert oct(run_secret_path(run_dir.root).stat().st_mode & 0o777) == "0o600"
    assert got["uid"] == 65534 and got["secret"] == "PermissionError", got
    assert got["weights"] == 0 and got["sample"] == 0, got
    assert alive, "the intruder's control stop reached the replay"
    assert seen and owned, "the run's own sessions get weights and samples"
    shutil.rmtree(base)
