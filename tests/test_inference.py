"""Central batched inference: exact equality with the local chain, dynamic batching, refusals, failover.

Real Zenoh sessions on loopback: a hub session of the test (it also answers ``weights/latest``), inference
servers in threads or as ``asrse3 inference`` subprocesses, remote policies asking them.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
from conftest import ROOT, block_scene, cli_command, start_cli, tiny_config

from actor.inference import BatchedPolicy, InferenceServer
from actor.policy import LearnedPolicy
from actor.remote import InferenceUnavailable, RemotePolicy
from common.act_wire import (
    ActReply,
    ActRequest,
    ErrorReply,
    decode_act_reply,
    decode_act_request,
    encode_act_reply,
    encode_act_request,
)
from common.config import Config, TransportConfig
from common.masks import action_mask
from common.runtime import RunOutcome
from common.transition import Observation, in_hand_channels
from common.transport import open_session, query_once
from common.wire import VERSION, WireSpec, encode_weights, pack_array
from learner.agent import Agent

pytestmark = pytest.mark.usefixtures("keep_torch_threads")


def _observations(cfg: Config, n: int, seed: int = 0) -> list[Observation]:
    rng = np.random.default_rng(seed)
    c = in_hand_channels(cfg.env.action_space)
    hm = block_scene(rng, n)
    top = 0.05 if cfg.env.action_space == "xyt" else 20.0
    return [
        Observation(hm[i], rng.uniform(0, top, (c, 24, 24)).astype(np.float32), bool(i % 2)) for i in range(n)
    ]


def _weights(cfg: Config, version: int = 1, seed: int = 0, run: str = "") -> bytes:
    torch.manual_seed(seed)
    agent = Agent(cfg)
    return encode_weights(version, 10 * version, agent.arch, agent.weights(), run=run)


@pytest.mark.parametrize("space", ["xyt", "6dof"])
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("mask", ["none", "objects"])
def test_batched_chain_returns_exactly_the_local_actions(space, precision, mask):
    cfg = tiny_config(
        f"env.action_space={space}",
        f"learner.precision={precision}",
        f"agent.action_mask={mask}",
        "inference.device=cpu",
    )
    message = _weights(cfg)
    local = LearnedPolicy(cfg, threads=None)
    local.apply(message)
    from common.wire import decode_weights

    server = BatchedPolicy(cfg)
    assert server.apply_weights(decode_weights(message)) and server.version == 1
    obs = _observations(cfg, 12)
    actions, qs = server.act_batch([ActRequest("a", i, o) for i, o in enumerate(obs)])
    expected = np.concatenate([local.act(o).actions for o in obs])
    assert actions.shape == (12, 3 if space == "xyt" else 6)
    np.testing.assert_array_equal(actions, expected)  # every level: pixel, θ (and z, φ, ψ)
    assert len(qs) == (2 if space == "xyt" else 5) and qs[0].shape == (12, 90, 90)
    assert len({tuple(a) for a in actions}) > 1  # the observations really differ
    allowed = action_mask(np.stack([o.heightmap for o in obs]), cfg.agent, np.array([o.holding for o in obs]))
    if mask == "objects":
        assert allowed[np.arange(12), actions[:, 0], actions[:, 1]].all()  # only above an object
        assert np.isneginf(qs[0][~allowed]).all() and np.isfinite(qs[0][allowed]).all()
    # the Q-maps travel to a remote actor (Rerun) as they are, −inf on masked pixels included
    spec = WireSpec.from_config(cfg)
    reply = decode_act_reply(encode_act_reply(3, "0", actions[0], 1, 12, [q[0] for q in qs]), spec)
    for got, want in zip(reply.q_values, qs, strict=True):
        np.testing.assert_array_equal(got, want[0])


def test_act_reply_refuses_nan_and_positive_infinite_q_values():
    spec = WireSpec.from_config(tiny_config())
    for bad in (np.nan, np.inf):
        q1 = np.zeros((90, 90), np.float32)
        q1[3, 4] = bad
        with pytest.raises(ValueError, match=r"q_values\[0\]"):
            decode_act_reply(encode_act_reply(1, "0", np.zeros(3, np.int64), 1, 1, [q1, np.zeros(8)]), spec)


def test_pretraining_weights_are_held_but_not_served():
    from common.wire import decode_weights

    cfg = tiny_config("inference.device=cpu")
    torch.manual_seed(0)
    agent = Agent(cfg)
    server = BatchedPolicy(cfg)
    assert server.apply_weights(
        decode_weights(encode_weights(1, 0, agent.arch, agent.weights(), phase="pretrain"))
    )
    assert server.version == 1 and not server.ready  # actors act only with self-play weights
    assert server.apply_weights(
        decode_weights(encode_weights(2, 5, agent.arch, agent.weights(), phase="selfplay"))
    )
    assert server.ready and server.phase == "selfplay"


def test_bf16_broadcast_halves_the_message_and_keeps_local_equal_to_remote():
    """The learner sends bf16 weights when actors run in bf16 autocast: half the bytes, decoded exactly to the
    values torch's bf16 conversion gives, and the local and the batched chain act identically on them."""
    from common.wire import decode_weights

    cfg = tiny_config("env.action_space=6dof", "inference.device=cpu")
    torch.manual_seed(0)
    agent = Agent(cfg)
    full = encode_weights(1, 0, agent.arch, agent.weights())
    half = encode_weights(1, 0, agent.arch, agent.weights(), bf16=True)
    assert len(half) < 0.52 * len(full)
    decoded = decode_weights(half)
    for name, value in agent.weights().items():
        expected = torch.from_numpy(value).to(torch.bfloat16).float().numpy()
        np.testing.assert_array_equal(decoded.tensors[name], expected, err_msg=name)
    local = LearnedPolicy(cfg, threads=None)
    local.apply(half)
    server = BatchedPolicy(cfg)
    server.apply_weights(decoded)
    obs = _observations(cfg, 8, seed=9)
    actions, qs = server.act_batch([ActRequest("a", i, o) for i, o in enumerate(obs)])
    np.testing.assert_array_equal(actions, np.concatenate([local.act(o).actions for o in obs]))
    exact = LearnedPolicy(cfg, threads=None)
    exact.apply(full)
    q_full = np.stack([exact.act(o).q_values[-1][0] for o in obs])
    assert np.abs(q_full - qs[-1]).max() < 1e-2  # bf16 autocast already rounds most weights this way


# -- an in-process server on a hub session --------------------------------------------------------------
class Hub:
    """The test's Zenoh session (others connect to it) answering ``weights/latest`` with ``self.weights``."""

    def __init__(self, port: int, cfg: Config) -> None:
        self.session = open_session(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
        self.weights: bytes | None = None
        self.asked = 0  # weights/latest queries answered or not
        self._q = self.session.declare_queryable(f"asrse3/{cfg.run.name}/weights/latest", self._answer)

    def _answer(self, query) -> None:  # noqa: ANN001 - zenoh.Query
        self.asked += 1
        if self.weights is not None:
            query.reply(query.key_expr, self.weights)
        query.drop()

    def close(self) -> None:
        self._q.undeclare()
        self.session.close()


def _cfg(port: int, *extra: str) -> Config:
    return tiny_config(
        "run.name=inference-test",
        "inference.device=cpu",
        "transport.shared_memory=false",
        f"transport.connect=[tcp/127.0.0.1:{port}]",
        *extra,
    )


class ServerThread:
    """An inference server (its own session, queryable and token, declared when constructed) serving in a
    thread; ``close`` stops it and waits for its teardown."""

    def __init__(self, cfg: Config, server_id: str = "0") -> None:
        self.server = InferenceServer(cfg, server_id)
        self.summary: dict = {}
        self.thread = threading.Thread(target=lambda: self.summary.update(self.server.run()), daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.stop.request(RunOutcome.STOPPED, "test")
        self.thread.join(10)
        assert not self.thread.is_alive() and self.summary["outcome"] == RunOutcome.STOPPED


@pytest.fixture
def hub(port):
    cfg = _cfg(port)
    h = Hub(port, cfg)
    yield h
    h.close()


def _ask(session, key: str, payload: bytes, spec: WireSpec, timeout: float = 5.0) -> ActReply | ErrorReply:
    for _ in range(50):  # the first queries after a queryable appears find no route yet
        data = query_once(session, key, payload, timeout)
        if data is not None:
            return decode_act_reply(data, spec)
        time.sleep(0.1)
    raise AssertionError(f"no reply on {key}")


def test_query_once_takes_no_error_reply_for_an_answer(hub, port):
    """zenoh answers a query nobody replied to in time with the error payload ``b"Timeout"``, and a queryable
    may reply with an error: neither is an answer (a weights or sample decoder would be fed b"Timeout")."""
    held: list = []
    silent = hub.session.declare_queryable("asrse3/q/silent", held.append)
    refusing = hub.session.declare_queryable("asrse3/q/err", lambda q: (q.reply_err(b"no"), q.drop()))
    answering = hub.session.declare_queryable(
        "asrse3/q/ok", lambda q: (q.reply(q.key_expr, b"yes"), q.drop())
    )
    session = open_session(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    try:
        deadline = time.monotonic() + 10
        while query_once(session, "asrse3/q/ok", None, 1.0) != b"yes":  # the routes exist
            assert time.monotonic() < deadline, "the ok queryable never answered"
        assert query_once(session, "asrse3/q/silent", None, 0.3) is None and held
        assert query_once(session, "asrse3/q/err", None, 1.0) is None
    finally:
        session.close()
        for q in (silent, refusing, answering):
            q.undeclare()


def _wait_weights(server: InferenceServer, version: int = 1) -> None:
    deadline = time.monotonic() + 15
    while server.policy.version < version:
        assert time.monotonic() < deadline, "the server never applied the weights"
        time.sleep(0.05)


def test_dynamic_batching_counts_batches_and_bounds_the_lone_wait(hub, port):
    cfg = _cfg(port, "inference.max_batch=4", "inference.max_wait_ms=400")
    spec = WireSpec.from_config(cfg)
    key = f"asrse3/{cfg.run.name}/act/0"
    srv = ServerThread(cfg)
    try:
        obs = _observations(cfg, 6)
        first = _ask(hub.session, key, encode_act_request("t", 1, obs[0]), spec)
        assert isinstance(first, ErrorReply) and first.code == "no_weights"
        hub.weights = _weights(cfg)
        _wait_weights(srv.server)
        lone = _ask(hub.session, key, encode_act_request("t", 2, obs[0]), spec)
        assert isinstance(lone, ActReply) and lone.batch == 1 and lone.request == 2
        assert 400 <= srv.server.counters.waits_ms[-1] <= 400 + 150  # closed by max_wait_ms, not later

        before = srv.server.counters.batches
        replies: dict[int, ActReply] = {}

        def ask(i: int) -> None:
            replies[i] = _ask(hub.session, key, encode_act_request(f"a{i}", 100 + i, obs[i]), spec)

        threads = [threading.Thread(target=ask, args=(i,)) for i in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(20)
        assert sorted(r.request for r in replies.values()) == list(range(100, 106))
        assert srv.server.counters.batches - before == 2  # 6 concurrent requests: batches of 4 and 2
        assert sorted(r.batch for r in replies.values()) == [2, 2, 4, 4, 4, 4]
        sizes, waits = srv.server.counters.batch_sizes[-2:], srv.server.counters.waits_ms[-2:]
        assert waits[sizes.index(4)] < 400  # the full batch closed at max_batch, before max_wait_ms
        local = LearnedPolicy(cfg, threads=None)
        local.apply(hub.weights)
        for i, r in replies.items():
            np.testing.assert_array_equal(r.action, local.act(obs[i]).actions[0])
            assert r.policy_version == 1 and r.server == "0" and r.q_values is None
    finally:
        srv.close()


def test_the_server_gates_weights_like_an_actor(hub, port):
    """The inference server takes weights through the actor's gate: a broadcast far ahead of the learner's
    confirmed version is checked with the learner (``weights/latest``) and not applied, another run's weights
    are refused, the learner's next version is applied."""
    from common.transport import DataPublisher

    cfg = _cfg(port)
    run = f"{cfg.run.name}:aaaa"
    hub.weights = _weights(cfg, version=1, run=run)
    srv = ServerThread(cfg)
    pub = DataPublisher(hub.session, f"asrse3/{cfg.run.name}/weights")
    try:
        _wait_weights(srv.server, 1)
        assert pub.wait_matched(10)

        def until(what: str, done) -> None:  # noqa: ANN001
            deadline = time.monotonic() + 15
            while not done():
                assert time.monotonic() < deadline, what
                time.sleep(0.02)

        asked = hub.asked
        pub.put(_weights(cfg, version=2**40, seed=1, run=run))
        until("the far-ahead broadcast was not checked with the learner", lambda: hub.asked > asked)
        pub.put(_weights(cfg, version=2, seed=1, run="other-run:bbbb"))
        until("another run's weights were not refused", lambda: srv.server.feed.refused == 1)
        assert srv.server.feed.client.gate.refused == {"other_run": 1}
        pub.put(_weights(cfg, version=2, seed=2, run=run))
        _wait_weights(srv.server, 2)
        time.sleep(0.3)  # nothing else is on its way
        assert srv.server.policy.version == 2 and srv.server.counters.weights_applied == 2
        assert srv.server.stats()["weights_refused"] == 1
    finally:
        pub.close()
        srv.close()


def test_malformed_requests_get_error_replies_and_cost_no_good_request(hub, port):
    cfg = _cfg(port, "inference.max_batch=8", "inference.max_wait_ms=300")
    spec = WireSpec.from_config(cfg)
    key = f"asrse3/{cfg.run.name}/act/0"
    hub.weights = _weights(cfg)
    srv = ServerThread(cfg)
    try:
        _wait_weights(srv.server)
        good = _observations(cfg, 1)[0]
        nan = Observation(np.full((90, 90), np.nan, np.float32), good.in_hand, False)
        mm = Observation(good.heightmap * 1000.0, good.in_hand, False)
        wrong = msgpack.packb(
            {
                "v": VERSION,
                "kind": "act_request",
                "actor": "x",
                "request": 7,
                "obs": {
                    "heightmap": pack_array(np.zeros((64, 64), np.float32)),
                    "in_hand": 0,
                    "holding": False,
                },
            }
        )
        bad = {
            "garbage": (b"\x00\xffnot msgpack", "msgpack"),
            "nan": (encode_act_request("x", 3, nan), "NaN"),
            "mm": (encode_act_request("x", 4, mm), "millimetres"),
            "shape": (wrong, "shape"),
        }
        out: dict[str, ActReply | ErrorReply] = {}

        def ask(name: str, payload: bytes) -> None:
            out[name] = _ask(hub.session, key, payload, spec)

        jobs = {name: payload for name, (payload, _) in bad.items()} | {
            "good": encode_act_request("x", 9, good)
        }
        threads = [threading.Thread(target=ask, args=item) for item in jobs.items()]
        for t in threads:
            t.start()
        for t in threads:
            t.join(20)
        for name, (_, words) in bad.items():
            assert isinstance(out[name], ErrorReply) and out[name].code == "bad_request", name
            assert words in out[name].reason, (name, out[name].reason)
        assert out["shape"].request == 7 and out["garbage"].request == -1
        assert isinstance(out["good"], ActReply) and out["good"].request == 9
        assert srv.server.counters.bad_requests == 4
        with_q = _ask(hub.session, key, encode_act_request("x", 10, good, q_values=True), spec)
        assert [q.shape for q in with_q.q_values] == [(90, 90), (8,)]
        assert tuple(with_q.action[:2]) == np.unravel_index(with_q.q_values[0].argmax(), (90, 90))
    finally:
        srv.close()


def test_request_decoder_names_the_field():
    spec = WireSpec.from_config(tiny_config())
    obs = Observation(np.zeros((90, 90), np.float32), np.zeros((1, 24, 24), np.float32), False)
    req = decode_act_request(encode_act_request("a", 5, obs), spec)
    assert req.request == 5 and req.obs.heightmap.dtype == np.float32
    with pytest.raises(ValueError, match="obs.in_hand"):
        decode_act_request(
            encode_act_request("a", 5, Observation(obs.heightmap, np.zeros((3, 24, 24)), False)), spec
        )
    with pytest.raises(ValueError, match="actor"):
        decode_act_request(encode_act_request("a", 5, obs).replace(b"\xa1a", b"\xa3a/b"), spec)


def test_remote_epsilon_stays_on_the_actor_and_matches_local(hub, port):
    cfg = _cfg(port, "inference.max_wait_ms=1")
    hub.weights = _weights(cfg, version=2)
    srv = ServerThread(cfg)
    session = open_session(cfg.transport)
    remote = RemotePolicy(session, cfg, "3", start_timeout=30)
    local = LearnedPolicy(cfg, threads=None)
    local.apply(hub.weights)
    try:
        obs = _observations(cfg, 10, seed=5)
        rng_remote, rng_local = np.random.default_rng(11), np.random.default_rng(11)
        steps = [remote.act(o, 0.5, rng_remote) for o in obs]
        expected = [local.act(o, 0.5, rng_local) for o in obs]
        for step, exp in zip(steps, expected, strict=True):
            np.testing.assert_array_equal(step.action, exp.actions[0])
            assert step.explored == bool(exp.explored[0])
        explored = sum(s.explored for s in steps)
        assert 0 < explored < len(obs)
        assert srv.server.counters.requests == len(obs) - explored  # explored steps asked no server
        # a greedy step carries the server's version, an explored one the newest version seen so far
        seen = np.maximum.accumulate([0 if s.explored else 2 for s in steps])
        assert [s.policy_version for s in steps] == list(seen)
    finally:
        remote.close()
        session.close()
        srv.close()


def test_a_hung_server_is_retried_then_the_request_fails(hub, port):
    """A server that is alive but never answers: the policy retries ``inference.retries`` times, then raises
    ``InferenceUnavailable`` (the actor drops the episode) instead of returning any action."""
    cfg = _cfg(port, "inference.timeout_s=0.3", "inference.retries=2")
    held = []
    hung = hub.session.declare_queryable(f"asrse3/{cfg.run.name}/act/hung", held.append)
    token = hub.session.liveliness().declare_token(f"asrse3/{cfg.run.name}/alive/inference/hung")
    session = open_session(cfg.transport)
    remote = RemotePolicy(session, cfg, "1")
    try:
        deadline = time.monotonic() + 10
        while remote.servers.alive != ["hung"]:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        t0 = time.monotonic()
        with pytest.raises(InferenceUnavailable, match="after 3 tries"):
            remote.act(_observations(cfg, 1)[0])
        assert 0.9 <= time.monotonic() - t0 < 5
        assert remote.counters["retries"] == 2 and remote.counters["unavailable"] == 1
    finally:
        remote.close()
        session.close()
        token.undeclare()
        hung.undeclare()


def test_a_remote_actor_drops_the_episode_when_no_server_answers(hub, port):
    """The actor service in remote mode: with a server alive but never answering, each episode is dropped at
    its first step — nothing is sent for it, no action is guessed — and the actor goes on to the next."""
    from actor.service import ActorService

    cfg = _cfg(
        port, "actor.inference=remote", "actor.episodes=2", "inference.timeout_s=0.3", "inference.retries=1"
    )
    hung = hub.session.declare_queryable(f"asrse3/{cfg.run.name}/act/hung", lambda q: None)
    token = hub.session.liveliness().declare_token(f"asrse3/{cfg.run.name}/alive/inference/hung")
    session = open_session(cfg.transport)
    try:
        service = ActorService(cfg, 4, session=session, flush_seconds=1.0)
        assert service.weights is None and service.remote is not None  # no networks, no weights
        summary = service.run()
    finally:
        session.close()
        token.undeclare()
        hung.undeclare()
    assert summary["dropped"] == 2 and summary["episodes"] == 0 and summary["steps"] == 0
    assert summary["unacked"] == 0


@pytest.mark.slow
def test_remote_policy_fails_over_when_its_server_is_killed(hub, port):
    """Two ``asrse3 inference`` processes; the one a remote policy uses is SIGKILLed mid-run: the policy
    carries on with the other one and every action still equals the local chain's; with none left it raises
    ``InferenceUnavailable`` after its retries instead of guessing."""
    cfg = _cfg(port, "inference.timeout_s=1.0", "inference.retries=2", "inference.max_wait_ms=2")
    hub.weights = _weights(cfg, version=4)
    sets = ["--set", "run.name=inference-test", "--set", "transport.shared_memory=false"]
    sets += ["--set", f"transport.connect=[tcp/127.0.0.1:{port}]", "--set", "model.width=0.125"]
    procs = {sid: start_cli("inference", "--id", sid, "--device", "cpu", *sets) for sid in ("a", "b")}
    session = open_session(cfg.transport)
    remote = RemotePolicy(session, cfg, "7", start_timeout=60)
    local = LearnedPolicy(cfg, threads=None)
    local.apply(hub.weights)
    try:
        deadline = time.monotonic() + 60
        while len(remote.servers.alive) < 2:
            assert time.monotonic() < deadline, "the inference servers did not come up"
            time.sleep(0.2)
        obs = _observations(cfg, 8, seed=3)
        used = []
        for i, o in enumerate(obs):
            if i == 3:
                procs[used[-1]].send_signal(signal.SIGKILL)
                procs[used[-1]].wait(10)
            step = remote.act(o)
            used.append(step.server)
            assert step.policy_version == 4 and not step.explored
            np.testing.assert_array_equal(step.action, local.act(o).actions[0])
        assert used[0] == used[2] and used[3] != used[2] and len(set(used[3:])) == 1
        survivor = used[-1]
        procs[survivor].send_signal(signal.SIGKILL)
        procs[survivor].wait(10)
        remote.start_timeout = 3.0
        t0 = time.monotonic()
        with pytest.raises(InferenceUnavailable):
            remote.act(obs[0])
        assert time.monotonic() - t0 < 15
    finally:
        remote.close()
        session.close()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
            p.communicate(timeout=10)


def _inference_pids(run_dir) -> list[int]:  # noqa: ANN001
    from common.rundir import RunDir

    config, found = str(RunDir(run_dir).config), []
    for proc in Path("/proc").iterdir():
        try:
            args = (proc / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if proc.name.isdigit() and config in args and "inference" in args:
            found.append(int(proc.name))
    return found


@pytest.mark.slow
def test_train_with_remote_actors_survives_a_killed_inference_server(tmp_path, expert_file):
    """``asrse3 train`` with ``actor.inference: remote`` and one inference server beside the learner: the
    episodes use advancing weight versions through the server; the server is SIGKILLed mid-run, the
    supervisor restarts it and the actors carry on (waiting or dropping an episode, never crashing)."""
    from common.rundir import RunDir

    run_dir = tmp_path / "run"
    cmd = cli_command(
        "train", "--config", str(ROOT / "deploy/configs/default.yaml"), "--expert", str(expert_file),
        "--actors", "2", "--minutes", "10", "--run-dir", str(run_dir), "--json",
        "--set", "run.name=ci-remote", "--set", "model.width=0.125", "--set", "learner.pretrain_steps=6",
        "--set", "learner.weights_every=2", "--set", "learner.target_update=4", "--set", "learner.batch_size=8",
        "--set", "replay.min_size=8", "--set", "actor.inference=remote", "--set", "inference.servers=1",
        "--set", "inference.timeout_s=1.0",
    )  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        before = _wait_remote_episode(run_dir, above=0)
        pids = _inference_pids(run_dir)
        assert pids, "no inference server process found"
        for pid in pids:
            os.kill(pid, signal.SIGKILL)
        _wait_remote_episode(run_dir, above=before)  # served by the restarted server, newer weights
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-3000:]
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["restarts"]["inference-0"] >= 1
    assert summary["restarts"]["actor-0"] == summary["restarts"]["actor-1"] == 0
    full = json.loads(RunDir(run_dir).summary.read_text())
    versions = [c["policy_version"] for c in full["curve"]]
    assert max(versions) > min(versions) >= 0, "episodes never used newer weights"
    # the restarted server, at the end
    server = json.loads(RunDir(run_dir).inference_summary("0").read_text())
    assert server["requests"] > 0 and server["policy_version"] > before
    actors = [json.loads(p.read_text()) for p in sorted(RunDir(run_dir).root.rglob("actor-*.json"))]
    assert actors and all(a["bad_weights"] == 0 and a["episodes"] > 0 for a in actors)
    assert "Traceback" not in RunDir(run_dir).log("actor-0").read_text()


def _wait_remote_episode(run_dir, above: int, timeout: float = 300.0) -> int:  # noqa: ANN001
    """Wait until ``asrse3 status`` hears an episode played with weights newer than ``above`` while the
    inference server is alive; that version."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        version = _remote_episode_version(run_dir)
        if version > above:
            return version
        time.sleep(1.0)
    raise AssertionError(
        f"no remote-actor episode with weights newer than version {above} in {timeout:.0f} s"
    )


def _remote_episode_version(run_dir) -> int:  # noqa: ANN001
    """The newest policy version of the episodes ``asrse3 status`` hears (0: none, or no server alive)."""
    from common.rundir import RunDir

    if not RunDir(run_dir).config.is_file():
        return 0
    status = subprocess.run(
        cli_command("status", "--run-dir", str(run_dir), "--seconds", "3", "--json"),
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    if status.returncode != 0 or not status.stdout.strip():
        return 0
    picture = json.loads(status.stdout)
    if "inference/0" not in picture.get("alive", []):
        return 0
    return max([int(e.get("policy_version", 0)) for e in picture.get("episodes", [])], default=0)
