"""Actor ids and incarnations without a supervisor (common/identity.py), with real Zenoh sessions on loopback."""

import threading
import time

import pytest
from conftest import free_port, tiny_config

from common.config import TransportConfig
from common.identity import (
    MAX_INCARNATION,
    IdentityError,
    claim_actor_id,
    next_incarnation,
    parse_id,
    parse_incarnation,
    rank_from_environment,
    resolve,
)
from common.keys import Keys
from common.rundir import RunDir
from common.transport import open_session
from replay.delivery import NEW_INCARNATION, STALE, Delivery


def test_parse_accepts_auto_and_integers_and_names_bad_values():
    assert parse_id("auto") is None and parse_id("7") == 7
    assert parse_incarnation("auto") is None and parse_incarnation("12") == 12
    with pytest.raises(IdentityError, match="--id"):
        parse_id("-1")
    with pytest.raises(IdentityError, match="--incarnation"):
        parse_incarnation("x")
    with pytest.raises(IdentityError, match="2\\^53"):
        parse_incarnation(str(2**53))


def test_incarnation_is_time_in_ms_and_grows_past_a_clock_that_went_back(tmp_path):
    first = next_incarnation(3, tmp_path, now_ms=1_800_000_000_000)
    assert first == 1_800_000_000_000
    # a restart on a host whose clock is 5 s behind still gets a larger incarnation
    second = next_incarnation(3, tmp_path, now_ms=1_799_999_995_000)
    assert second == first + 1
    assert next_incarnation(4, tmp_path, now_ms=5) == 5, "ids have their own records"
    assert 1.7e12 < next_incarnation(0) < MAX_INCARNATION, "no run folder: plain Unix time in ms"
    # the replay lets the time-based incarnation of a restart supersede the previous one
    delivery = Delivery()
    delivery.accept("3", first, 0)
    assert delivery.classify("3", second, 0) == NEW_INCARNATION
    assert delivery.classify("3", first - 1, 5) == STALE


def test_rank_comes_from_srun_tasks_and_indexed_jobs_only():
    assert rank_from_environment({"SLURM_PROCID": "2", "SLURM_STEP_ID": "4"}) == 2
    assert rank_from_environment({"SLURM_PROCID": "0"}) is None, "the batch shell is not a task"
    assert rank_from_environment({"JOB_COMPLETION_INDEX": "5", "ASRSE3_ACTOR_ID_BASE": "100"}) == 105
    assert rank_from_environment({}) is None
    with pytest.raises(IdentityError, match="SLURM_PROCID"):
        rank_from_environment({"SLURM_PROCID": "x", "SLURM_STEP_ID": "0"})


def _client(port: int):
    return open_session(
        TransportConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"], shared_memory=False)
    )


def _wait_gone(session, key: str, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0)):
        assert time.monotonic() < deadline, f"{key} still alive {timeout} s after it was undeclared"
        time.sleep(0.1)


def test_concurrent_claims_get_distinct_lowest_free_ids():
    port = free_port()
    router = open_session(
        TransportConfig(mode="router", listen=[f"tcp/127.0.0.1:{port}"], shared_memory=False)
    )
    keys = Keys("ci-identity")
    sessions = [_client(port) for _ in range(5)]
    try:
        holder = sessions[0]
        alive0 = holder.liveliness().declare_token(keys.alive("actor", "0"))
        alive2 = holder.liveliness().declare_token(keys.alive("actor", "2"))
        results: dict[int, tuple[int, object]] = {}

        def claim(i: int) -> None:
            results[i] = claim_actor_id(sessions[i], keys, settle=0.5)

        threads = [threading.Thread(target=claim, args=(i,)) for i in range(1, 5)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        ids = sorted(ident for ident, _ in results.values())
        assert ids == [1, 3, 4, 5], f"claimed {ids} beside live actors 0 and 2"
        # an actor that leaves frees its id for the next one to join
        alive2.undeclare()
        winner = next(i for i, (ident, _) in results.items() if ident == 3)
        results[winner][1].undeclare()
        # leaving is done when the router has told the others: claim only once the winner no longer sees id 2
        _wait_gone(sessions[winner], keys.alive("actor", "2"))
        ident, token = claim_actor_id(sessions[winner], keys, settle=0.5)
        assert ident == 2
        token.undeclare()
        alive0.undeclare()
    finally:
        for s in sessions:
            s.close()
        router.close()


def test_resolve_numbers_rank_and_claim(tmp_path, monkeypatch):
    for name in ("SLURM_PROCID", "SLURM_STEP_ID", "JOB_COMPLETION_INDEX", "ASRSE3_ACTOR_ID_BASE"):
        monkeypatch.delenv(name, raising=False)
    port = free_port()
    cfg = tiny_config(
        "run.name=ci-resolve", "transport.mode=client", f"transport.connect=[tcp/127.0.0.1:{port}]"
    )
    given = resolve(cfg, "3", "7")
    assert (given.actor_id, given.incarnation) == (3, 7)
    monkeypatch.setenv("SLURM_PROCID", "4")
    monkeypatch.setenv("SLURM_STEP_ID", "0")
    ranked = resolve(cfg, "auto", "auto", tmp_path)
    assert ranked.actor_id == 4
    assert RunDir(tmp_path).actor_incarnation(4).read_text().strip() == str(ranked.incarnation)
    monkeypatch.delenv("SLURM_PROCID")
    router = open_session(
        TransportConfig(mode="router", listen=[f"tcp/127.0.0.1:{port}"], shared_memory=False)
    )
    try:
        first = resolve(cfg, "auto", "auto")
        second = resolve(cfg, "auto", "auto")
        assert (first.actor_id, second.actor_id) == (0, 1), "the first claim holds its id until closed"
        first.close()
        third = resolve(cfg, "auto", "auto")
        assert third.actor_id == 0
        second.close()
        third.close()
    finally:
        router.close()
