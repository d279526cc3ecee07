"""The lifecycle every role process shares (docs/design.md §1, §9): CLI scaffolding, stop, control, outcome.

A role (actor, learner, replay, or a new one) is a class holding a ``RoleRuntime`` and a ``run()`` that
returns its summary dict with an ``outcome``; its CLI is a few lines::

    @command("asrse3 myrole")
    def myrole_main(argv=None) -> int:
        ap = role_parser("asrse3 myrole", "what it does")
        args = ap.parse_args(argv)
        cfg = load_args_config(args)
        return run_role(lambda stop: MyRole(cfg, RunDir.for_config(cfg, args.run_dir), stop=stop), args.json)

    class MyRole(Service):
        def __init__(self, cfg, run_dir, stop=None, session=None):
            self.runtime = RoleRuntime(cfg, "myrole", 0, stop=stop, session=session)
            with self.runtime.guard():          # a failure here closes what was opened so far
                self.thing = self.runtime.enter(Thing(self.runtime.session))
                self.runtime.announce()         # the liveliness token, once the role is ready
        def run(self) -> dict:
            with self:                          # closes everything, in reverse order, at the end
                while not self.runtime.stop.is_set(): ...
            return {"outcome": self.runtime.outcome(finished=...)}

- ``common.cli.command`` turns the project's own errors (``common.errors.Asrse3Error``) into one line on stderr and exit
  code 2, Ctrl-C into exit 130; anything else is a bug and keeps its traceback.
- ``Stop`` is a ``threading.Event`` that remembers why it was set; ``install_stop_signals`` maps SIGTERM to
  ``STOPPED`` and SIGINT to ``INTERRUPTED``; a ``control`` message ``stop`` gives ``STOPPED``.
- ``ControlListener`` decodes ``control`` messages addressed to ``*``, ``<role>`` or ``<role>/<id>``.
- ``RunOutcome`` is what every role reports (summary ``outcome``, its last log line, its exit code); the
  supervisor reads exit codes through ``RunOutcome.from_exit_code``.
- ``Periodic`` declares a cadence (every N seconds, or every N of any counter) once.
- Teardown is bounded: the Zenoh session closes within ``SESSION_CLOSE_SECONDS`` (zenoh 1.10's close can
  stall, ``common.transport.close_within``), and ``run_role`` ends the process ``TEARDOWN_SECONDS`` after a
  stop (or the start of the teardown) whatever still blocks, after writing every thread's stack to stderr.
  What a role must keep is durable before it acknowledges or reports it, so leaving early loses nothing.
- SIGUSR1 writes every thread's stack to stderr (the role's log) and the role goes on: what a role that
  seems stuck is doing, without a debugger. faulthandler writes it from C, so it works even when no Python
  thread can run.
"""

from __future__ import annotations

import contextlib
import enum
import faulthandler
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, Protocol, TypeVar

import zenoh

from common.cli import EXIT_INTERRUPTED, setup_logging
from common.config import Config
from common.keys import Keys
from common.loglimit import RefusalLog
from common.security import for_role
from common.transport import DataPublisher, close_stalled, close_within, declare_alive, open_session
from common.wire import WireError, decode_control

log = logging.getLogger(__name__)

T = TypeVar("T")

SESSION_CLOSE_SECONDS = 5.0
TEARDOWN_SECONDS = 30.0  # from a stop to the process's end, at most (Slurm and the supervisor wait longer)


class RunOutcome(enum.StrEnum):
    """How a role (or a whole run) ended; the same four words everywhere."""

    FINISHED = "finished"  # its work is done: episode budget, total steps
    STOPPED = "stopped"  # asked to stop: SIGTERM or a control ``stop``
    INTERRUPTED = "interrupted"  # Ctrl-C
    FAILED = "failed"  # an error ended it

    @property
    def exit_code(self) -> int:
        return {"finished": 0, "stopped": 0, "interrupted": EXIT_INTERRUPTED, "failed": 1}[self.value]

    @classmethod
    def from_exit_code(cls, code: int) -> RunOutcome:
        """The outcome a process's exit status stands for (a clean 0 does not say finished from stopped;
        the supervisor only needs to know it was not a failure)."""
        if code == 0:
            return cls.FINISHED
        if code in (EXIT_INTERRUPTED, -signal.SIGINT):
            return cls.INTERRUPTED
        if code == -signal.SIGTERM:
            return cls.STOPPED
        return cls.FAILED


class Stop(threading.Event):
    """A stop request that remembers its outcome and why (the first request wins)."""

    def __init__(self) -> None:
        super().__init__()
        self.outcome: RunOutcome | None = None
        self.reason = ""
        self.closing = threading.Event()  # the role began its teardown (stopped or not): run_role bounds it

    def request(self, outcome: RunOutcome = RunOutcome.STOPPED, reason: str = "") -> None:
        if self.outcome is None:
            self.outcome, self.reason = outcome, reason
        super().set()

    def set(self) -> None:
        self.request()


_STOP_SIGNALS = {
    signal.SIGTERM: (RunOutcome.STOPPED, "SIGTERM"),
    signal.SIGINT: (RunOutcome.INTERRUPTED, "SIGINT"),
}
_signalled: list[Stop] = []  # the stop the signal watcher sets (the newest installed)


def install_stop_signals(stop: Stop) -> Stop:
    """SIGTERM → ``stop`` with ``STOPPED``, SIGINT → ``INTERRUPTED`` (call from the main thread); returns ``stop``.
    SIGUSR1 writes every thread's stack to stderr and changes nothing else.

    The stop is set by a watcher thread that the signal wakes (``signal.set_wakeup_fd``), never by the
    Python-level handler, which does nothing. Two reasons: a handler runs on the main thread between
    bytecodes, so a main thread blocked in a native call would never run it; and a handler that sets an
    ``Event`` takes the event's lock, so a second signal arriving while the first handler holds that lock
    (under Slurm a role gets the step's SIGTERM and the one its role.sh forwards) re-enters, waits on the
    lock forever, and freezes every thread that touches the stop, the teardown deadline's included."""
    if not _signalled:
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)
        signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
        threading.Thread(target=_watch_signals, args=(read_fd,), name="stop-signals", daemon=True).start()
    _signalled[:] = [stop]
    for signum in _STOP_SIGNALS:  # last: a signal from here on reaches the watcher and ``stop``
        signal.signal(signum, _ignore_in_handler)
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # kill -USR1 PID: all stacks to stderr
    return stop


def ignore_stop_signals() -> None:
    """Once a role's teardown is done: a late SIGTERM or SIGINT (a supervisor's duplicate) must not kill the
    process while the interpreter exits, when Python has put the default handlers back."""
    for signum in _STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)


def _ignore_in_handler(signum: int, frame: object) -> None:
    """Installed so the C-level handler writes the signal to the wakeup fd (and the default action, ending
    the process, is not taken); the watcher thread acts on it."""


def _watch_signals(read_fd: int) -> None:
    while True:
        for signum in os.read(read_fd, 64):
            if signum in _STOP_SIGNALS:
                _signalled[0].request(*_STOP_SIGNALS[signum])


class ControlListener:
    """``control`` messages for one role: ``stop`` sets the stop, ``pause`` / ``resume`` hold and release.

    The Zenoh callback only decodes and sets flags (it never blocks); bad messages are counted and logged.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, role: str, ident: str | int, stop: Stop) -> None:
        self.targets = ("*", role, f"{role}/{ident}")
        self.name = f"{role}/{ident}"
        self.stop = stop
        self.bad = 0
        self.refusals = RefusalLog(log, f"{self.name}: bad control messages")
        self._running = threading.Event()
        self._running.set()
        self._sub = session.declare_subscriber(keys.control, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode_control(sample.payload.to_bytes())
        except WireError as exc:
            self.bad += 1
            self.refusals.warn("malformed", "%s: ignored a bad control message: %s", self.name, exc)
            return
        if msg.target not in self.targets:
            return
        log.info("%s: control %s", self.name, msg.command)
        if msg.command == "stop":
            self.stop.request(RunOutcome.STOPPED, "control stop")
        elif msg.command == "pause":
            self._running.clear()
        else:
            self._running.set()

    @property
    def paused(self) -> bool:
        return not self._running.is_set()

    def wait_while_paused(self) -> None:
        """Return once resumed or stopped."""
        while self.paused and not self.stop.is_set():
            self._running.wait(0.1)

    def close(self) -> None:
        self._sub.undeclare()
        self.refusals.flush(force=True)


class RoleRuntime:
    """The shared resources of one role process, opened on one ``ExitStack``: the Zenoh session (unless one
    is given; a given session is not closed), the control listener, the stats publisher and, on
    ``announce``, the liveliness token ``alive/<role>/<id>``. ``close`` releases them in reverse order."""

    def __init__(
        self,
        cfg: Config,
        role: str,
        ident: str | int,
        *,
        stop: Stop | None = None,
        session: zenoh.Session | None = None,
    ) -> None:
        self.cfg, self.role, self.ident = cfg, role, str(ident)
        self.keys = Keys(cfg.run.name)
        self.stop = stop if stop is not None else Stop()
        self.stack = contextlib.ExitStack()
        with self.guard():
            if session is None:  # secure profile: the role's own user unless the config names one
                session = open_session(for_role(cfg.transport, role, ident))
                self.stack.callback(close_session, session, f"{role}/{ident}")
            self.session = session
            self.control = self.enter(ControlListener(self.session, self.keys, role, ident, self.stop))
            self.stats = self.push(
                DataPublisher(self.session, self.keys.stats(role, ident), block=False), "close"
            )

    @contextlib.contextmanager
    def guard(self) -> Iterator[None]:
        """Close everything opened so far if the block raises (a constructor failing mid-way)."""
        try:
            yield
        except BaseException:
            self.close()
            raise

    def push(self, resource: T, method: str) -> T:
        """Register ``resource.<method>()`` for teardown and return the resource."""
        self.stack.callback(getattr(resource, method))
        return resource

    def enter(self, resource: T) -> T:
        """Register ``resource.close()`` for teardown and return the resource."""
        return self.push(resource, "close")

    def announce(self) -> None:
        """Declare the liveliness token: the role is up (it vanishes at ``close`` or when the process dies)."""
        self.push(declare_alive(self.session, self.keys, self.role, self.ident), "undeclare")

    def publish_stats(self, data: dict[str, Any]) -> None:
        from common.wire import encode_stats

        self.stats.put(encode_stats(self.role, self.ident, data))

    def outcome(self, finished: bool) -> RunOutcome:
        """``FINISHED`` when the role's work is done, else why it was stopped."""
        if finished:
            return RunOutcome.FINISHED
        return self.stop.outcome or RunOutcome.STOPPED

    def close(self) -> None:
        self.stop.closing.set()
        self.stack.close()


def close_session(session: zenoh.Session, name: str) -> None:
    """Close a role's session, waiting at most ``SESSION_CLOSE_SECONDS``; a stalled close is logged and left
    behind (``run_role`` then ends the process without the interpreter's exit, which would block on it)."""
    if not close_within(session, SESSION_CLOSE_SECONDS):
        log.warning(
            "%s: the zenoh session did not close within %.0f s; leaving it (the process exits without it)",
            name,
            SESSION_CLOSE_SECONDS,
        )


def bound_teardown(stop: Stop, seconds: float) -> threading.Thread:
    """A daemon thread that ends the process ``seconds`` after ``stop`` is set or the teardown began, with
    the stop's exit code, after writing every thread's stack to stderr (so a hang can be diagnosed)."""

    def watch() -> None:
        while not (stop.wait(0.5) or stop.closing.is_set()):
            pass
        time.sleep(seconds)
        code = (stop.outcome or RunOutcome.STOPPED).exit_code
        log.error(
            "still running %.0f s after the stop (%s); thread stacks follow, then exit %d without the rest of "
            "the teardown",
            seconds,
            stop.reason or "teardown",
            code,
        )
        faulthandler.dump_traceback(sys.stderr, all_threads=True)
        _exit_now(code)

    thread = threading.Thread(target=watch, name="teardown-deadline", daemon=True)
    thread.start()
    return thread


def _exit_now(code: int) -> None:
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


class Service:
    """Base of the role services: a context manager over ``self.runtime`` (set by the subclass)."""

    runtime: RoleRuntime

    @property
    def stop(self) -> Stop:
        return self.runtime.stop

    def close(self) -> None:
        self.runtime.close()

    def __enter__(self) -> Service:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RoleService(Protocol):
    def run(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


class Periodic:
    """A cadence declared once (Sample Factory's ``periodic``): ``due()`` is True, and restarts the period,
    once ``interval`` has passed on ``clock`` (seconds by default; any counter, e.g. a step count)."""

    def __init__(self, interval: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.interval, self.clock = interval, clock
        self.last = clock()

    def due(self) -> bool:
        now = self.clock()
        if now - self.last < self.interval:
            return False
        self.last = now
        return True


def run_role(make: Callable[[Stop], RoleService], as_json: bool) -> int:
    """Install the stop signals, build the role (its constructor cleans up after itself when it fails), run
    it, log and optionally print its summary; the exit code is the outcome's."""
    setup_logging()
    stop = install_stop_signals(Stop())
    bound_teardown(stop, TEARDOWN_SECONDS)
    service = make(stop)
    try:
        summary = service.run()
    finally:
        service.close()
        ignore_stop_signals()
    outcome = RunOutcome(summary["outcome"])
    log.info(
        "outcome %s%s: %s",
        outcome,
        f" ({stop.reason})" if stop.reason else "",
        json.dumps(summary, default=str),
    )
    if as_json:
        print(json.dumps(summary, default=str), flush=True)
    if close_stalled():  # the interpreter's exit would wait on the stalled session again
        _exit_now(outcome.exit_code)
    return outcome.exit_code
