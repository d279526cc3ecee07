"""The replay service over real Zenoh on loopback, as separate processes.

- publishers with drops and duplicates injected: every transition ends up in the table exactly once;
- kill -9 of the replay mid-stream and a restart: every acknowledged transition is back exactly once;
- a rogue publisher's malformed messages are rejected and counted, the service and its data stay intact;
- the two ways acknowledged transitions were lost (issue 23): an actor id restarted with the same explicit
  incarnation, and a restart after a newer incarnation's expert rows and an older one's self-play rows;
- a second replay on the same storage folder refuses to start, in one line naming the holder's pid;
- a full disk (a real 2 MiB tmpfs, where the test may mount one): nothing is acknowledged that is not
  stored, the replay stays up and says so in its log and stats, and resumes by itself once there is space.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import episode, free_port, run_cli

from actor.outbox import TransitionSender
from common.config import TransportConfig, load_config
from common.errors import Asrse3Error
from common.keys import Keys
from common.transition import Observation, Transition
from common.transport import DataPublisher, Faults, QueueSubscriber, open_session
from common.wire import (
    BatchMessage,
    WireSpec,
    decode_stats,
    decode_transition,
    encode_control,
    encode_transition,
)
from learner.batches import request_batch
from replay.segment_log import SegmentLog

SPEC = WireSpec.from_config(load_config(None))
EPISODE = 5


def height(seq: int) -> float:
    return 0.0005 * (seq % 400)


def synthetic(actor_idx: int, seq: int, expert: bool = False) -> Transition:
    """Transition ``seq`` of an actor; its identity is in the action, its obs/next_obs in the heights."""

    def obs(s: int) -> Observation:
        return Observation(
            np.full(SPEC.heightmap_shape, height(s), np.float32),
            np.zeros(SPEC.in_hand_shape, np.float32),
            False,
        )

    action = np.array([seq % 90, seq // 90, actor_idx], dtype=np.int64)
    done = seq % EPISODE == EPISODE - 1
    return Transition(obs(seq), action, float(done), done, obs(seq + 1), EPISODE - seq % EPISODE, expert)


def publish(
    port: int, run: str, actor_idx: int, n: int, faults: tuple[float, float], delay: float, out, mode: str
) -> None:
    """A publisher process: send ``n`` transitions through a TransitionSender with faults, wait for acks."""
    session = open_session(TransportConfig(mode=mode, connect=[f"tcp/127.0.0.1:{port}"]))
    fault = Faults(drop=faults[0], duplicate=faults[1], seed=actor_idx)
    sender = TransitionSender(
        session, Keys(run), f"actor{actor_idx}", 1, outbox_size=32, resend_seconds=0.3, faults=fault
    )
    for seq in range(n):
        sender.send(synthetic(actor_idx, seq), episode=seq // EPISODE, t=seq % EPISODE)
        time.sleep(delay)
    ok = sender.flush(timeout=60.0)
    out.put((actor_idx, ok, fault.dropped, fault.duplicated, sender.outbox.resent))
    sender.close()
    session.close()


class Replay:
    """A replay subprocess (``asrse3 replay``) plus a test-side Zenoh session connected to it.

    Peer mode listening on ``port`` by default; with ``router_port`` all three are clients of that router.
    """

    def __init__(self, tmp: Path, router_port: int | None = None, storage: Path | None = None) -> None:
        self.port = router_port or free_port()
        self.mode = "client" if router_port else "peer"
        self.run = f"t{self.port}"
        self.keys = Keys(self.run)
        self.storage = storage or tmp / "replay"
        self.config = tmp / "run.yaml"
        endpoint = f"tcp/127.0.0.1:{self.port}"
        transport = {"mode": "client", "connect": [endpoint]} if router_port else {"listen": [endpoint]}
        cfg = {
            "run": {"name": self.run, "out_dir": str(tmp / "runs")},
            "transport": transport,
            "replay": {"storage_dir": str(self.storage), "min_size": 1, "selfplay_capacity": 1000},
        }
        self.config.write_text(yaml.safe_dump(cfg))
        self.log = tmp / "replay.log"
        self.proc: subprocess.Popen | None = None
        self.session = None
        self.stats_sub = None

    def start(self) -> None:
        cmd = [sys.executable, "-m", "common.cli", "replay", "--config", str(self.config)]
        self.proc = subprocess.Popen(cmd, stdout=self.log.open("a"), stderr=subprocess.STDOUT)
        if self.session is None:
            self.session = open_session(
                TransportConfig(mode=self.mode, connect=[f"tcp/127.0.0.1:{self.port}"])
            )
            self.stats_sub = QueueSubscriber(self.session, self.keys.stats("replay", 0))
        self.wait_alive()

    def wait_alive(self, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.log.read_text()
            if any(
                r.ok is not None
                for r in self.session.liveliness().get(self.keys.alive("replay", 0), timeout=0.5)
            ):
                return
            time.sleep(0.2)
        raise AssertionError(f"replay did not come up:\n{self.log.read_text()}")

    def stats(self, timeout: float = 10.0) -> dict:
        """The next stats message published after this call."""
        self.stats_sub.drain(1000)
        item = self.stats_sub.get(timeout=timeout)
        assert item is not None, "no stats from the replay"
        return decode_stats(item[1]).data

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()

    def stop(self) -> None:
        """Ask the replay to stop over ``control`` and wait for a clean exit."""
        DataPublisher(self.session, self.keys.control).put(encode_control("stop", "replay"))
        assert self.proc.wait(timeout=20) == 0, self.log.read_text()

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.kill()
        if self.session is not None:
            self.session.close()

    def logged_ids(self) -> list[tuple[str, int, int]]:
        """(actor, incarnation, seq) of every record in the segment logs (the replay must be stopped)."""
        ids = []
        for table in ("expert", "selfplay"):
            for kind, item in SegmentLog(self.storage / table).replay():
                if kind == "record":
                    msg = decode_transition(item, SPEC)
                    ids.append((msg.actor, msg.incarnation, msg.seq))
        return ids


@pytest.fixture
def replay(tmp_path):
    r = Replay(tmp_path)
    r.start()
    yield r
    r.close()


def start_publishers(replay: Replay, counts: list[int], faults: tuple[float, float], delay: float = 0.0):
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    procs = [
        ctx.Process(target=publish, args=(replay.port, replay.run, i, n, faults, delay, out, replay.mode))
        for i, n in enumerate(counts)
    ]
    for p in procs:
        p.start()
    return procs, out


def finish(procs, out) -> list[tuple]:
    results = [out.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=30)
        assert p.exitcode == 0
    return results


def check_batch(replay: Replay, n_by_actor: dict[int, int]) -> None:
    """Sampled rows are real transitions: identity from the action, heights matching obs and next_obs."""
    reply = request_batch(replay.session, replay.keys, SPEC, 32, "selfplay", timeout=10.0)
    assert isinstance(reply, BatchMessage), reply
    b = reply.batch
    seq = b.action[:, 0] + 90 * b.action[:, 1]
    assert all(seq[i] < n_by_actor[int(b.action[i, 2])] for i in range(len(b)))
    assert np.allclose(b.heightmap[:, 0, 0], [height(s) for s in seq], atol=1e-4)
    assert np.allclose(b.next_heightmap[:, 45, 45], [height(s + 1) for s in seq], atol=1e-4)
    assert np.array_equal(b.done, seq % EPISODE == EPISODE - 1)


def expected_ids(counts: list[int]) -> set[tuple[str, int, int]]:
    return {(f"actor{i}", 1, s) for i, n in enumerate(counts) for s in range(n)}


def test_drops_and_duplicates_give_exactly_once(replay):
    counts = [80, 60]
    procs, out = start_publishers(replay, counts, faults=(0.2, 0.2))
    results = finish(procs, out)
    assert all(ok for _, ok, *_ in results), results
    assert sum(r[2] for r in results) > 0 and sum(r[3] for r in results) > 0  # faults really happened
    stats = replay.stats()
    assert stats["sizes"] == {"expert": 0, "selfplay": sum(counts)}
    # a fair-share deferral is not a loss (not acknowledged, so resent; the sizes above count every row once)
    assert stats["duplicates"] > 0 and set(stats["rejected"]) <= {"over_fair_share"}, stats
    assert stats["frames"]["selfplay"] < 2 * sum(counts)  # out-of-order resends cannot share their frame
    check_batch(replay, dict(enumerate(counts)))
    replay.stop()
    ids = replay.logged_ids()
    assert len(ids) == len(set(ids)) and set(ids) == expected_ids(counts)


def test_kill_9_mid_stream_then_restart_restores_every_acked_transition(replay):
    counts = [150]
    procs, out = start_publishers(replay, counts, faults=(0.05, 0.05), delay=0.01)
    deadline = time.monotonic() + 60
    while replay.stats()["inserted"]["selfplay"] < 30:
        assert time.monotonic() < deadline
    replay.kill()  # SIGKILL mid-stream: no flush, no goodbye
    replay.start()
    results = finish(procs, out)
    assert results[0][1], results
    stats = replay.stats()
    assert stats["sizes"]["selfplay"] == 150
    replay.kill()
    replay.start()  # a restart with nothing in flight: everything comes back from the log alone
    stats = replay.stats()
    assert stats["sizes"]["selfplay"] == 150 and stats["inserted"]["selfplay"] == 150
    check_batch(replay, {0: 150})
    replay.stop()
    ids = replay.logged_ids()
    assert len(ids) == len(set(ids)) and set(ids) == expected_ids(counts)


def test_rogue_messages_are_rejected_and_counted(replay):
    procs, out = start_publishers(replay, [40], faults=(0.0, 0.0))
    assert finish(procs, out)[0][1]
    rogue = DataPublisher(replay.session, replay.keys.transitions("rogue"))
    good = synthetic(0, 3)
    nan = synthetic(0, 4)
    nan.obs.heightmap[3, 3] = np.nan
    bad_index = synthetic(0, 5)
    bad_index.action = np.array([90, 0, 0])
    meta = dict(incarnation=1, episode=0, t=0, seq=0)
    for payload in (
        b"\x00\x01 not msgpack",
        encode_transition(nan, actor="rogue", half=False, **meta),
        encode_transition(bad_index, actor="rogue", **meta),
        encode_transition(good, actor="actor0", **meta),  # claims to be another actor
        encode_control("stop", "nobody"),
    ):
        rogue.put(payload)
    deadline = time.monotonic() + 20
    while sum((stats := replay.stats())["rejected"].values()) < 5:
        assert time.monotonic() < deadline, stats
    assert stats["rejected"] == {"malformed": 4, "actor_mismatch": 1}
    assert stats["sizes"]["selfplay"] == 40 and replay.proc.poll() is None
    assert stats["frames"]["selfplay"] <= 1.3 * 40  # in-order delivery: one frame per step (48 for 40)
    text = replay.log.read_text()
    assert "from 'rogue'" in text and "NaN or infinite" in text and "out of range" in text
    check_batch(replay, {0: 40})


def test_through_a_router_in_client_mode(tmp_path):
    """The multi-host layout: `asrse3 router`, replay and actor as clients of it."""
    port = free_port()
    router = subprocess.Popen(
        [sys.executable, "-m", "common.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    replay = Replay(tmp_path, router_port=port)
    try:
        time.sleep(1.0)
        replay.start()
        procs, out = start_publishers(replay, [25], faults=(0.1, 0.1))
        assert finish(procs, out)[0][1]
        assert replay.stats()["sizes"]["selfplay"] == 25
        check_batch(replay, {0: 25})
        replay.stop()
    finally:
        replay.close()
        router.terminate()
        assert router.wait(timeout=20) == 0


def _sender(replay: Replay, incarnation: int) -> TransitionSender:
    """An in-process sender for ``actor0`` on the test's session (what an actor process runs)."""
    return TransitionSender(
        replay.session, replay.keys, "actor0", incarnation, outbox_size=64, resend_seconds=0.3
    )


def _send(sender: TransitionSender, seqs: range, expert: bool = False) -> None:
    for s in seqs:
        sender.send(synthetic(0, s, expert), episode=s // EPISODE, t=s % EPISODE)


def test_the_same_explicit_incarnation_twice_is_refused_not_acked_as_duplicates(replay):
    first = _sender(replay, 7)
    _send(first, range(20))
    assert first.flush(30.0)
    first.close()
    second = _sender(replay, 7)  # a new process given the same --incarnation: its seqs start at 0 again
    refusal = ""
    try:
        _send(second, range(20, 40))  # other transitions than the first process sent
        second.flush(10.0)
    except Asrse3Error as exc:
        refusal = str(exc)
    acked = first.outbox.acked + second.outbox.acked
    second.close()
    stored = replay.stats()["sizes"]["selfplay"]
    assert stored == acked == 20, f"{acked} acknowledged, {stored} stored"
    assert "incarnation 7" in refusal and "last one seen" in refusal and "\n" not in refusal, refusal


def test_a_restart_after_newer_expert_rows_and_older_selfplay_rows_loses_nothing(replay):
    older = _sender(replay, 1)
    _send(older, range(30))  # self-play rows of incarnation 1
    assert older.flush(30.0)
    older.close()
    newer = _sender(replay, 2)
    _send(newer, range(10), expert=True)  # expert rows of incarnation 2 (restored first)
    assert newer.flush(30.0)
    replay.kill()
    replay.start()
    _send(newer, range(10, 30), expert=True)
    assert newer.flush(30.0)
    acked = newer.outbox.acked
    newer.close()
    sizes = replay.stats()["sizes"]
    assert sizes == {"expert": acked, "selfplay": 30}, f"{acked} expert rows acknowledged, stored {sizes}"


def test_a_second_replay_on_the_same_storage_refuses_in_one_line(replay):
    holder = replay.proc.pid
    cfg = replay.config.read_text().replace(str(replay.port), str(free_port()))
    other = replay.config.with_name("other.yaml")
    other.write_text(cfg)
    done = run_cli("replay", "--config", str(other), timeout=60)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr[-2000:]
    assert f"in use by another replay (pid {holder} on" in lines[0] and str(replay.storage) in lines[0]
    replay.kill()  # kill -9: the kernel drops the lock, a new replay starts at once
    replay.start()


def _fill(folder: Path) -> Path:
    """A file that takes every free byte of ``folder``'s file system."""
    filler = folder / "filler"
    with filler.open("wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 65536)
        except OSError:
            pass
        try:
            while True:
                f.write(b"\0" * 512)
        except OSError:
            pass
    return filler


@pytest.fixture
def small_disk(tmp_path):
    """A 2 MiB tmpfs mounted at ``tmp_path/small`` (skipped where this test may not mount one)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    cmd = ["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)]
    if os.geteuid() != 0 or subprocess.run(cmd, capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root); the disk-full test needs one")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=True)


def test_disk_full_stops_acks_keeps_the_replay_up_and_resumes_by_itself(tmp_path, small_disk):
    replay = Replay(tmp_path, storage=small_disk / "replay")
    try:
        replay.start()
        sender = _sender(replay, 1)
        rng = np.random.default_rng(0)
        steps = [tr for _ in range(4) for tr in episode(rng, 10, spec=SPEC)]  # random heights: ~16 KB each
        for i, tr in enumerate(steps[:10]):
            sender.send(tr, episode=i // 10, t=i % 10)
        assert sender.flush(30.0)
        filler = _fill(small_disk)
        for i, tr in enumerate(steps[10:], start=10):
            sender.send(tr, episode=i // 10, t=i % 10)
        assert not sender.flush(4.0)
        stats = replay.stats()
        assert "No space left on device" in stats["storage_error"] and stats["write_failures"] > 0
        assert stats["sizes"]["selfplay"] == sender.outbox.acked < 40 and replay.proc.poll() is None
        filler.unlink()  # space is back: the outbox's resends are stored and acknowledged
        assert sender.flush(60.0)
        stats = replay.stats()
        assert stats["storage_error"] == "" and stats["sizes"]["selfplay"] == 40
        sender.close()
        text = replay.log.read_text()
        assert text.count("cannot write to") == 1 and "takes writes again" in text, text[-3000:]
        replay.kill()
        replay.start()
        assert replay.stats()["sizes"]["selfplay"] == 40
    finally:
        replay.close()
