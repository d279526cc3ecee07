"""Weights versions never repeat across learner restarts; actors take only their run's weights, never far ahead.

The version rule: the learner persists each version before publishing it and continues above it after a
restart (even from an older checkpoint). The actor's gate: weights of another run are refused; a broadcast
far ahead of the learner's confirmed version, or with another run identity, is checked with the learner
(``weights/latest``) first, and a forged broadcast cannot ratchet the confirmed version.
"""

from __future__ import annotations

import types

import pytest

from actor.weights import APPLY, CONFIRM, MAX_AHEAD, REFUSE, WeightsGate
from learner.versions import RUN_ID_FILE, VERSION_FILE, VersionCounter, VersionFileError, run_identity


def test_versions_persist_before_use_and_continue_after_restart(tmp_path):
    counter = VersionCounter(tmp_path)
    assert [counter.next() for _ in range(3)] == [1, 2, 3]
    assert (tmp_path / VERSION_FILE).read_text() == "3\n"
    # a restart from a checkpoint taken at version 1 continues above 3, never reusing 2 or 3
    assert VersionCounter(tmp_path, floor=1).next() == 4
    # a checkpoint ahead of the file (copied from elsewhere) wins
    assert VersionCounter(tmp_path, floor=10).next() == 11
    (tmp_path / VERSION_FILE).write_text("garbage")
    with pytest.raises(VersionFileError, match="not a version number"):
        VersionCounter(tmp_path)


def test_run_identity_is_made_once_per_run_folder(tmp_path):
    first = run_identity(tmp_path, "5h1")
    assert first.startswith("5h1:") and len(first) == len("5h1:") + 16
    assert run_identity(tmp_path, "5h1") == first
    (tmp_path / "other").mkdir()
    assert run_identity(tmp_path / "other", "5h1") != first
    (tmp_path / RUN_ID_FILE).write_text("x")
    assert run_identity(tmp_path, "5h1") != first  # unreadable id: a new one


def _w(run: str, version: int) -> types.SimpleNamespace:
    return types.SimpleNamespace(run=run, version=version)


def test_gate_refuses_other_runs_and_far_ahead_versions():
    gate = WeightsGate("r")
    assert gate.broadcast(_w("other:aaaa", 1)) == REFUSE
    assert gate.refused == {"other_run": 1}
    assert gate.broadcast(_w("", 1)) == APPLY  # no identity (a tool): pinned as such
    assert gate.broadcast(_w("r:real", 1)) == CONFIRM  # the learner's identity differs: ask it
    gate.identity = None
    assert gate.broadcast(_w("r:real", 1)) == APPLY and gate.identity == "r:real"
    assert gate.broadcast(_w("r:real", MAX_AHEAD)) == APPLY
    assert gate.broadcast(_w("r:real", 2**40)) == CONFIRM  # far ahead: ask the learner first
    assert gate.broadcast(_w("r:forged", 3)) == CONFIRM  # another identity: ask the learner first
    assert gate.confirmed == 0, "broadcasts must not move the confirmed version"
    # the learner answers version 40: now broadcasts up to 40 + MAX_AHEAD are taken directly
    assert gate.answer(_w("r:real", 40), held=MAX_AHEAD) == (APPLY, False)
    assert gate.broadcast(_w("r:real", 40 + MAX_AHEAD)) == APPLY
    assert gate.broadcast(_w("r:real", 41 + MAX_AHEAD)) == CONFIRM


def test_gate_answer_replaces_forged_weights_and_follows_a_new_run_folder():
    gate = WeightsGate("r")
    assert gate.answer(_w("r:real", 5), held=0) == (APPLY, True)  # first weights of this actor
    # a forged broadcast within reach was applied (version 5 + MAX_AHEAD); the learner's answer is lower:
    # the held weights are not the learner's, so its answer replaces them
    assert gate.broadcast(_w("r:real", 5 + MAX_AHEAD)) == APPLY
    assert gate.answer(_w("r:real", 7), held=5 + MAX_AHEAD) == (APPLY, True)
    # the learner restarted in a new run folder: new identity, lower versions, applied anyway
    assert gate.broadcast(_w("r:new", 1)) == CONFIRM
    assert gate.answer(_w("r:new", 1), held=7) == (APPLY, True)
    assert gate.identity == "r:new" and gate.confirmed == 1
    assert gate.answer(_w("x:new", 9), held=1) == (REFUSE, False)


def test_weights_carry_the_run_identity():
    import numpy as np

    from common.wire import WireError, decode_weights, encode_weights

    tensors = {"w": np.ones((2, 3), np.float32)}
    assert (
        decode_weights(encode_weights(3, 30, "a", tensors, run="r:0123456789abcdef")).run
        == "r:0123456789abcdef"
    )
    assert decode_weights(encode_weights(3, 30, "a", tensors)).run == ""
    with pytest.raises(WireError, match="field 'run'"):
        decode_weights(encode_weights(3, 30, "a", tensors, run="x" * 300))


def test_a_restarted_learner_never_reuses_a_version(tmp_path):
    """Crash after publishing past the last checkpoint: the restart continues above the newest version,
    with the same run identity; the weights it serves carry both."""
    import time

    from conftest import tiny_config

    from common.transport import query_once
    from common.wire import decode_weights
    from learner.service import LearnerService

    cfg = tiny_config("run.name=vers", "learner.threads=1")
    run_dir = tmp_path / "run"
    with LearnerService(cfg, run_dir) as first:
        first._publish_weights()
        ckpt = first.checkpoint()  # taken at version 1
        first._publish_weights()
        first._publish_weights()
        assert first.version == 3
        identity = first.weights.run
    assert identity.startswith("vers:")  # closed without a final checkpoint: a crash after version 3
    with LearnerService(cfg, run_dir, resume=ckpt) as again:
        assert again.version == 3
        again._publish_weights()
        deadline = time.monotonic() + 30
        while again.weights.latest_version != 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        served = decode_weights(
            query_once(again.runtime.session, again.runtime.keys.weights_latest, None, 10.0)
        )
    assert (served.version, served.run) == (4, identity)


def test_actor_weights_client_refuses_forged_and_foreign_weights(port):
    """A real ``WeightsClient`` over Zenoh: a version 2^40 broadcast is checked with the learner and not
    applied, another run's weights are refused, a learner restarted in a new run folder is followed."""
    import time

    from conftest import tiny_config

    from actor.policy import LearnedPolicy
    from actor.weights import WeightsClient
    from common.config import TransportConfig
    from common.keys import Keys
    from common.runtime import Stop
    from common.transport import DataPublisher, open_session
    from common.wire import encode_weights
    from learner.agent import QActing

    cfg = tiny_config("run.name=gate")
    keys, tensors = Keys("gate"), QActing(cfg, device="cpu").weights()
    learned = LearnedPolicy(cfg, threads=None)
    latest = {"data": encode_weights(1, 1, learned.arch, tensors, run="gate:aaaa")}
    learner = open_session(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    actor = open_session(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    answer = learner.declare_queryable(
        keys.weights_latest, lambda q: (q.reply(q.key_expr, latest["data"]), q.drop())
    )
    client = WeightsClient(actor, keys, learned, Stop(), "0")
    pub = DataPublisher(learner, keys.weights)
    try:
        assert pub.wait_matched(10)

        def deliver(version: int, run: str) -> bool:
            pub.put(encode_weights(version, version, learned.arch, tensors, run=run))
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                data = client._sub.take()
                if data is not None:
                    return client._apply(data)
                time.sleep(0.01)
            raise AssertionError("the broadcast did not arrive")

        assert deliver(1, "gate:aaaa") and learned.version == 1
        assert (
            not deliver(2**40, "gate:aaaa") and learned.version == 1
        )  # checked with the learner: it is at 1
        assert not deliver(2, "other:aaaa") and client.refused == 1
        time.sleep(2.1)  # past the confirmation rate limit
        latest["data"] = encode_weights(1, 1, learned.arch, tensors, run="gate:bbbb")
        assert deliver(1, "gate:bbbb") and client.gate.identity == "gate:bbbb" and learned.version == 1
        assert deliver(2, "gate:bbbb") and learned.version == 2
    finally:
        client.close()
        answer.undeclare()
        actor.close()
        learner.close()
