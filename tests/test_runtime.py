"""The shared role lifecycle (``common.runtime``), over real Zenoh sessions on loopback.

- ``Stop``, ``RunOutcome`` and ``Periodic`` do what the roles rely on;
- the control listener obeys only messages for its role and counts bad ones;
- an actor, replay or learner whose constructor fails mid-way (after its session, and for the actor its
  liveliness token, exist) leaves no session, no token and no open file behind;
- the replay stops on SIGTERM (outcome ``stopped``, exit 0), on SIGINT (``interrupted``, exit 130) and on a
  control ``stop``, reporting the outcome the same way as every role (the summary's ``outcome``);
- a role whose teardown hangs still ends within ``TEARDOWN_SECONDS`` of its stop, or of the start of its
  teardown when it finished by itself, with the outcome's exit code and every thread's stack on stderr.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import ROOT, start_cli, tiny_config

from common.config import TransportConfig
from common.keys import Keys
from common.runtime import ControlListener, Periodic, RunOutcome, Stop
from common.transport import DataPublisher, open_session
from common.wire import encode_control


def _wait(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


@pytest.fixture
def hub(port):
    """A test session listening on loopback, and the transport overrides of a role connecting to it."""
    session = open_session(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    yield session, [f'transport.connect=["tcp/127.0.0.1:{port}"]', "transport.shared_memory=false"]
    session.close()


def _open_files_under(folder: Path) -> list[str]:
    """Files under ``folder`` this process holds open (from /proc/self/fd)."""
    paths = (os.readlink(fd) for fd in Path("/proc/self/fd").iterdir() if fd.is_symlink())
    return [p for p in paths if p.startswith(str(folder))]


def _tokens(session, keys: Keys) -> list[str]:
    return [
        str(r.ok.key_expr) for r in session.liveliness().get(keys.alive_all, timeout=1.0) if r.ok is not None
    ]


def test_stop_keeps_the_first_outcome_and_outcomes_map_to_exit_codes():
    stop = Stop()
    assert not stop.is_set() and stop.outcome is None
    stop.request(RunOutcome.INTERRUPTED, "SIGINT")
    stop.request(RunOutcome.STOPPED, "control stop")
    assert stop.is_set() and stop.outcome is RunOutcome.INTERRUPTED and stop.reason == "SIGINT"
    plain = Stop()
    plain.set()
    assert plain.outcome is RunOutcome.STOPPED
    codes = {o: o.exit_code for o in RunOutcome}
    assert codes == {
        RunOutcome.FINISHED: 0,
        RunOutcome.STOPPED: 0,
        RunOutcome.INTERRUPTED: 130,
        RunOutcome.FAILED: 1,
    }
    assert RunOutcome.from_exit_code(0) is RunOutcome.FINISHED
    assert RunOutcome.from_exit_code(130) is RunOutcome.INTERRUPTED
    assert RunOutcome.from_exit_code(-signal.SIGTERM) is RunOutcome.STOPPED
    for code in (1, 2, -signal.SIGKILL):
        assert RunOutcome.from_exit_code(code) is RunOutcome.FAILED
    assert json.dumps({"outcome": RunOutcome.STOPPED}) == '{"outcome": "stopped"}'


def test_periodic_fires_once_per_interval_on_any_clock():
    now = [0.0]
    timer = Periodic(2.0, clock=lambda: now[0])
    fired = []
    for t in range(9):
        now[0] = float(t)
        fired.append(timer.due())
    assert fired == [False, False, True, False, True, False, True, False, True]


def test_control_listener_obeys_only_its_own_targets(hub):
    session, _ = hub
    keys = Keys("ctl")
    stop = Stop()
    listener = ControlListener(session, keys, "actor", 3, stop)
    pub = DataPublisher(session, keys.control)
    try:
        assert pub.wait_matched(5)
        pub.put(b"not a control message")
        pub.put(encode_control("pause", "actor/3"))
        _wait(lambda: listener.paused, 5, "the pause")
        assert listener.bad == 1
        pub.put(encode_control("resume", "learner"))  # someone else's
        pub.put(encode_control("stop", "actor/4"))
        time.sleep(0.3)
        assert listener.paused and not stop.is_set()
        pub.put(encode_control("resume", "*"))
        _wait(lambda: not listener.paused, 5, "the resume")
        listener.wait_while_paused()  # returns at once when running
        pub.put(encode_control("stop", "actor"))
        _wait(stop.is_set, 5, "the stop")
        assert stop.outcome is RunOutcome.STOPPED and stop.reason == "control stop"
    finally:
        pub.close()
        listener.close()


def test_a_flood_of_bad_control_messages_logs_a_bounded_number_of_lines(hub, caplog):
    session, _ = hub
    keys = Keys("ctl-flood")
    listener = ControlListener(session, keys, "actor", 3, Stop())
    pub = DataPublisher(session, keys.control)
    try:
        assert pub.wait_matched(5)
        with caplog.at_level(logging.WARNING, logger="common.runtime"):
            for _ in range(300):
                pub.put(b"not a control message")
            _wait(lambda: listener.bad == 300, 10, "300 bad messages")
            listener.close()  # the summary of what was counted, not logged
    finally:
        pub.close()
    lines = [r.getMessage() for r in caplog.records if r.name == "common.runtime"]
    assert len(lines) == listener.refusals.first + 1, lines[-3:]
    assert "actor/3: bad control messages: 290 more not logged one by one" in lines[-1]


def test_actor_constructor_failing_after_its_token_leaves_no_session_or_token(hub, monkeypatch):
    import actor.service

    session, transport = hub
    cfg = tiny_config("run.name=ctor", "env.task=2s", *transport)
    keys = Keys(cfg.run.name)
    seen: list[str] = []

    def failing_sender(*args, **kwargs):
        _wait(lambda: bool(_tokens(session, keys)), 20, "the actor's liveliness token")
        seen.extend(_tokens(session, keys))
        raise RuntimeError("the outbox could not be built")

    monkeypatch.setattr(actor.service, "TransitionSender", failing_sender)
    with pytest.raises(RuntimeError, match="outbox could not be built"):
        actor.service.ActorService(cfg, 0, policy="random")
    assert seen == [keys.alive("actor", "0")]  # the token existed while the constructor ran
    _wait(lambda: not list(session.info.peers_zid()), 10, "the actor's session to close")
    assert _tokens(session, keys) == []


def test_replay_constructor_failing_after_its_session_closes_it_and_its_logs(hub, monkeypatch, tmp_path):
    import replay.service

    session, transport = hub
    cfg = tiny_config("run.name=ctor2", f"replay.storage_dir={tmp_path / 'replay'}", *transport)

    def failing_queryable(*args, **kwargs):
        _wait(lambda: bool(list(session.info.peers_zid())), 20, "the replay's session")
        raise RuntimeError("no queryable today")

    monkeypatch.setattr(replay.service, "QueueQueryable", failing_queryable)
    with pytest.raises(RuntimeError, match="no queryable today"):
        replay.service.ReplayService(cfg)
    _wait(lambda: not list(session.info.peers_zid()), 10, "the replay's session to close")
    assert _open_files_under(tmp_path / "replay") == []  # the segment logs were closed too
    # the storage lock's file stays (unlocked: no open file above)
    assert sorted(p.name for p in (tmp_path / "replay").iterdir()) == ["expert", "replay.lock", "selfplay"]
    assert _tokens(session, Keys(cfg.run.name)) == []


def test_learner_constructor_failing_after_its_session_closes_it(
    hub, monkeypatch, tmp_path, keep_torch_threads
):
    import learner.service

    session, transport = hub
    cfg = tiny_config("run.name=ctor3", "learner.threads=1", *transport)

    def failing_weights_server(*args, **kwargs):
        _wait(lambda: bool(list(session.info.peers_zid())), 20, "the learner's session")
        raise RuntimeError("no weights server today")

    monkeypatch.setattr(learner.service, "WeightsServer", failing_weights_server)
    with pytest.raises(RuntimeError, match="no weights server today"):
        learner.service.LearnerService(cfg, tmp_path / "run")
    _wait(lambda: not list(session.info.peers_zid()), 10, "the learner's session to close")
    assert _tokens(session, Keys(cfg.run.name)) == []


def _start_replay(tmp_path, port: int, name: str):
    args = ["--set", f"run.name={name}", "--set", f"replay.storage_dir={tmp_path / name}"]
    args += ["--set", f'transport.listen=["tcp/127.0.0.1:{port}"]', "--json"]
    return start_cli("replay", *args)


def _wait_alive(session, keys: Keys, proc) -> None:
    def up() -> bool:
        assert proc.poll() is None, proc.communicate()[1]
        return keys.alive("replay", 0) in _tokens(session, keys)

    _wait(up, 60, "the replay's liveliness token")


@pytest.mark.parametrize(
    ("how", "code", "outcome"),
    [("sigterm", 0, "stopped"), ("sigint", 130, "interrupted"), ("control", 0, "stopped")],
)
def test_replay_reports_its_typed_outcome(tmp_path, port, how, code, outcome):
    name = f"out-{how}"
    keys = Keys(name)
    proc = _start_replay(tmp_path, port, name)
    session = open_session(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    try:
        _wait_alive(session, keys, proc)
        if how == "control":
            pub = DataPublisher(session, keys.control)
            assert pub.wait_matched(10)
            pub.put(encode_control("stop", "replay"))
        else:
            proc.send_signal(signal.SIGTERM if how == "sigterm" else signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        session.close()
    assert proc.returncode == code, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["outcome"] == outcome and summary["sizes"] == {"expert": 0, "selfplay": 0}
    assert f"outcome {outcome}" in err


# A role whose close never returns (what a stalled zenoh close or a stuck thread looks like to run_role).
_HANGING_ROLE = """
import sys, threading
from common import runtime
runtime.TEARDOWN_SECONDS = 1.0

class HangsInClose:
    def __init__(self, stop):
        self.stop = stop
    def run(self):
        if sys.argv[1] == "finish":
            return {"outcome": "finished"}
        print("running", flush=True)
        self.stop.wait()
        return {"outcome": "stopped"}
    def close(self):
        self.stop.closing.set()
        threading.Event().wait()

sys.exit(runtime.run_role(HangsInClose, False))
"""


def _run_role_script(
    script: str, *args: str, signal_it: Callable[[subprocess.Popen], None] | None = None
) -> tuple[int, str, float]:
    """Run a role ``script``; with ``signal_it``, call it on the process once the role printed "running".
    (exit code, stderr, seconds from that call, or from the start, to its exit)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", script, *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        start = time.monotonic()
        if signal_it is not None:
            assert proc.stdout.readline().strip() == "running"
            start = time.monotonic()
            signal_it(proc)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, err, time.monotonic() - start


def _sigterm(proc: subprocess.Popen, for_seconds: float = 0.0) -> None:
    """One SIGTERM, then more as fast as they go for ``for_seconds`` (or until the process ended)."""
    start = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    while time.monotonic() - start < for_seconds and proc.poll() is None:
        proc.send_signal(signal.SIGTERM)


@pytest.mark.parametrize("how", ["sigterm", "finish"])
def test_a_role_whose_teardown_hangs_still_exits_with_its_stacks_on_stderr(how):
    code, err, seconds = _run_role_script(
        _HANGING_ROLE, how, signal_it=_sigterm if how == "sigterm" else None
    )
    assert code == 0, err
    assert seconds < 10
    assert "still running 1 s after the stop" in err
    assert "in close" in err and "Thread" in err  # faulthandler's dump names the blocked frame


# A role whose main thread the signal cannot interrupt: SIGTERM is masked there, as deaf as a main thread
# stuck in a native call, where Python's main-thread handler never gets to run.
_DEAF_MAIN_THREAD = """
import signal, sys, time
from common import runtime
runtime.TEARDOWN_SECONDS = 1.0

class DeafRole:
    def __init__(self, stop):
        self.stop = stop
    def run(self):
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
        print("running", flush=True)
        time.sleep(120)
        return {"outcome": "finished"}
    def close(self):
        pass

sys.exit(runtime.run_role(DeafRole, False))
"""


def test_sigterm_stops_a_role_whose_main_thread_is_stuck():
    code, err, seconds = _run_role_script(_DEAF_MAIN_THREAD, signal_it=_sigterm)
    assert code == 0, err
    assert seconds < 10
    assert "still running 1 s after the stop (SIGTERM)" in err
    assert "in run" in err  # the dump shows where the main thread was stuck


# A role that waits on its stop the way the actor's flow gate does, sent SIGTERMs for 1.5 s: a handler that
# set the stop itself was re-entered by the next signal, inside the stop's own lock (the actor froze that way
# under Slurm, where it gets the step's SIGTERM and the one role.sh forwards) or deep enough for a
# RecursionError here.
_WAITS_ON_ITS_STOP = """
import sys, time
from common import runtime

class Waits:
    def __init__(self, stop):
        self.stop = stop
    def run(self):
        print("running", flush=True)
        while not self.stop.is_set():
            self.stop.wait(0.001)
        end = time.monotonic() + 1.0  # a teardown that takes a while, checking its stop, as signals go on
        while time.monotonic() < end:
            self.stop.wait(0.001)
        return {"outcome": "stopped"}
    def close(self):
        pass

sys.exit(runtime.run_role(Waits, False))
"""


def test_a_burst_of_sigterms_stops_a_role_cleanly():
    for _ in range(3):
        code, err, seconds = _run_role_script(_WAITS_ON_ITS_STOP, signal_it=lambda p: _sigterm(p, 1.5))
        assert code == 0, err
        assert seconds < 10 and "still running" not in err, err
        assert "outcome stopped (SIGTERM)" in err


def test_sigusr1_writes_the_stacks_and_the_role_goes_on():
    def dump_then_stop(proc: subprocess.Popen) -> None:
        proc.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        assert proc.poll() is None, "SIGUSR1 ended the role"
        proc.send_signal(signal.SIGTERM)

    code, err, _ = _run_role_script(_WAITS_ON_ITS_STOP, signal_it=dump_then_stop)
    assert code == 0, err
    dump = err[: err.index("outcome stopped")]
    assert "most recent call first" in dump and "in run" in dump  # the main thread, in the role's run()
