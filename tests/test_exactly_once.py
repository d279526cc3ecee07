"""Exactly-once over any history (issue 23): every transition the replay acknowledged is in its tables
after a restart, once, whatever the interleaving of actor ids, incarnations (newer, reused, older),
expert and self-play rows, lost and duplicated messages, lost acks, replay kills (with a torn tail left by
a write the kill cut short) and clean restarts.

A hypothesis property over the real ``ReplayService`` ingest and restore code, its real segment-log files
and its real ``Delivery`` (only Zenoh is left out: messages go to ``ReplayService.ingest`` as the ingest
thread hands them over, and the acks and refusals it returns are delivered, or lost, by the test). The
example budget is fixed and derandomized, so CI runs the same examples every time (about 30 s here).
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from conftest import free_port
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from common.config import TransportConfig, load_config
from common.keys import Keys
from common.rundir import RunDir
from common.transition import Observation, Transition
from common.transport import open_session
from common.wire import WireSpec, encode_transition
from replay.segment_log import FRAMES, RECORD
from replay.service import ReplayService

SPEC = WireSpec.from_config(load_config(None))
ACTORS = ("0", "1")


def _transition(uid: int, expert: bool, done: bool) -> Transition:
    """A transition whose identity ``uid`` is in its action (so a restored row says which it is)."""
    obs = Observation(
        np.zeros(SPEC.heightmap_shape, np.float32), np.zeros(SPEC.in_hand_shape, np.float32), False
    )
    return Transition(obs, np.array([uid % 90, uid // 90, 0]), float(done), done, obs, 1, expert)


@dataclass
class Proc:
    """One actor process: its incarnation, boot and outbox (unacknowledged payloads by seq)."""

    actor: str
    incarnation: int
    boot: int
    expert: bool  # an expert actor sends expert rows (the expert table, restored first), others self-play
    next_seq: int = 0
    unacked: dict[int, bytes] = field(default_factory=dict)
    acked: dict[int, bytes] = field(default_factory=dict)
    refused: bool = False


class World:
    """The actors, the network between them and the replay, and what the replay acknowledged."""

    def __init__(self, root: Path, session) -> None:
        self.run_dir = RunDir(root)
        self.cfg = load_config(None, ["replay.segment_bytes=1024", "replay.selfplay_capacity=4096"])
        self.session = session
        self.keys = Keys(self.cfg.run.name)
        self.procs: list[Proc] = []
        self.last: dict[str, int] = {}
        self.network: list[tuple[str, bytes]] = []
        self.uid_of: dict[tuple[str, int, int, int], int] = {}  # (actor, incarnation, boot, seq) -> uid
        self.acked: set[int] = set()
        self.replay = self._start()

    def _start(self) -> ReplayService:
        return ReplayService(self.cfg, session=self.session, run_dir=self.run_dir)

    def start_proc(self, actor: str, which: str, expert: bool) -> None:
        """A new process of ``actor`` with an incarnation newer than, the same as or older than the last."""
        last = self.last.get(actor, -1)
        inc = {"newer": last + 1, "same": max(last, 0), "older": max(last - 1, 0)}[which]
        self.last[actor] = max(last, inc)
        self.procs.append(
            Proc(actor, inc, 1000 + len(self.procs), expert)
        )  # a sender's boot is random: unique

    def send(self, p: Proc, k: int) -> None:
        for _ in range(k):
            uid = len(self.uid_of)
            seq, p.next_seq = p.next_seq, p.next_seq + 1
            self.uid_of[(p.actor, p.incarnation, p.boot, seq)] = uid
            tr = _transition(uid, p.expert, done=seq % 3 == 2)
            meta = dict(actor=p.actor, incarnation=p.incarnation, episode=seq // 3, t=seq % 3, seq=seq)
            payload = encode_transition(tr, boot=p.boot, **meta)
            p.unacked[seq] = payload
            self.network.append((self.keys.transitions(p.actor), payload))

    def round(self, rng: random.Random, lose_acks: bool, drop: float = 0.2) -> None:
        """Deliver the network's messages in a random order (some dropped), as one or two ingest rounds."""
        items = [m for m in self.network if rng.random() >= drop]
        rng.shuffle(items)
        self.network = []
        cut = rng.randrange(len(items) + 1)
        for part in (items[:cut], items[cut:]):
            answer = self.replay.ingest(part)
            if not lose_acks:
                self._deliver(answer)

    def _deliver(self, answer) -> None:
        for p in self.procs:
            if (p.actor, p.incarnation, p.boot) in answer.refused:
                p.refused = True
            for seq in answer.acks.get((p.actor, p.incarnation, p.boot), []):
                if seq in p.unacked:
                    p.acked[seq] = p.unacked.pop(seq)
                    self.acked.add(self.uid_of[(p.actor, p.incarnation, p.boot, seq)])

    def kill(self, torn: bool, rng: random.Random) -> None:
        """The replay dies (what was in flight to it is lost) and comes back; ``torn``: a write it was doing
        when it died left part of a frame at the end of a segment file."""
        self.replay.close()
        self.network = []
        if torn:
            table = rng.choice(("expert", "selfplay"))
            segments = sorted((self.run_dir.replay_storage(self.cfg) / table).glob("seg-*.log"))
            if segments:
                frame = FRAMES.pack(b"x" * 300, RECORD)
                with segments[-1].open("ab") as f:
                    f.write(frame[: rng.randrange(1, len(frame))])
        self.replay = self._start()

    def restored(self) -> list[int]:
        """The uid of every row in the replay's tables."""
        uids = []
        for table in self.replay.storage.tables:
            if table.size:
                batch, _, _ = table.gather(np.arange(table.size))
                uids += (batch.action[:, 0] + 90 * batch.action[:, 1]).tolist()
        return uids


OPS = st.one_of(
    st.tuples(
        st.just("start"),
        st.sampled_from(ACTORS),
        st.sampled_from(("newer", "same", "older")),
        st.booleans(),
    ),
    st.tuples(st.just("send"), st.integers(0, 7), st.integers(1, 6)),
    st.tuples(st.just("resend"), st.integers(0, 7)),
    st.tuples(st.just("duplicate"), st.integers(0, 7)),
    st.tuples(st.just("round"), st.booleans()),
    st.tuples(st.just("kill"), st.booleans()),
    st.tuples(st.just("restart")),
)


def _apply(world: World, op: tuple, rng: random.Random) -> None:
    kind = op[0]
    procs = world.procs
    if kind == "start":
        world.start_proc(op[1], op[2], op[3])
    elif kind in ("send", "resend", "duplicate") and procs:
        p = procs[op[1] % len(procs)]
        if kind == "send" and not p.refused:
            world.send(p, op[2])
        elif kind == "resend":
            world.network += [(world.keys.transitions(p.actor), m) for m in p.unacked.values()]
        elif kind == "duplicate":
            world.network += [(world.keys.transitions(p.actor), m) for m in p.acked.values()]
    elif kind == "round":
        world.round(rng, lose_acks=op[1])
    elif kind == "kill":
        world.kill(op[1], rng)
    elif kind == "restart":
        world.replay.close()
        world.replay = world._start()


@pytest.fixture(scope="module")
def session():
    s = open_session(TransportConfig(listen=[f"tcp/127.0.0.1:{free_port()}"]))
    yield s
    s.close()


@settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(ops=st.lists(OPS, min_size=1, max_size=40), seed=st.integers(0, 2**16))
@example(  # issue 23: a restart after a newer incarnation's expert rows and an older one's self-play rows
    ops=[("start", "0", "newer", False), ("send", 0, 6), ("round", False), ("start", "0", "newer", True)]
    + [("send", 1, 1), ("round", False), ("restart",), ("send", 1, 4)],
    seed=1,
)
@example(  # issue 23: a second process given the same incarnation, its seqs from 0 again
    ops=[("start", "0", "newer", False), ("send", 0, 3), ("round", False), ("start", "0", "same", False)]
    + [("send", 1, 3)],
    seed=1,
)
def test_every_acknowledged_transition_is_restored_exactly_once(tmp_path_factory, session, ops, seed):
    root = tmp_path_factory.mktemp("run")
    rng = random.Random(seed)
    world = World(root, session)
    try:
        for op in ops:
            _apply(world, op, rng)
        for p in world.procs:  # the live processes resend until all is acknowledged (or they are refused)
            world.network += [(world.keys.transitions(p.actor), m) for m in p.unacked.values()]
        world.round(random.Random(0), lose_acks=False, drop=0.0)
        world.kill(torn=False, rng=rng)
        uids = world.restored()
        assert len(uids) == len(set(uids)), "a transition restored twice"
        assert world.acked <= set(uids), f"acknowledged but not restored: {sorted(world.acked - set(uids))}"
        owner = {uid: key[:3] for key, uid in world.uid_of.items()}
        assert set(uids) <= set(owner)
        stored = {owner[u] for u in uids}
        for p in world.procs:  # refused only for another process's stored incarnation as new or newer
            if p.refused:
                assert any(a == p.actor and i >= p.incarnation and b != p.boot for a, i, b in stored), p
    finally:
        world.replay.close()
