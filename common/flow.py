"""Flow control from the replay to the self-play actors (docs/design.md §11): ``flow`` carries hold / go.

The replay's two-sided rate limiter (``replay.ratelimit``) decides; ``FlowPublisher`` puts the state on
``asrse3/<run>/flow`` when it changes and refreshes it every ``REFRESH_SECONDS`` (actors that start later,
a restarted replay, or a put lost under congestion — flow puts use DROP so the replay's threads never
block on a slow actor — converge within one refresh). ``FlowGate`` is the actor's side: a subscriber whose
callback only stores the newest state, and ``wait`` that blocks between env steps while the state is
``hold``. A held actor keeps its unacknowledged transitions in its outbox (the resend timer and acks go on),
so holding loses and duplicates nothing; it only delays the next env step. A ``hold`` not refreshed within
``HOLD_TTL`` seconds (the replay is gone) lapses to ``go``: a dead replay then stops the actor through its
full outbox instead, and a hold can never outlive the process that imposed it.

Message: msgpack map ``{v, kind: "flow", state, inserts, samples, ratio}`` (the limiter's counters, for the
actors' log line), validated like every wire message.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import msgpack
import zenoh

from common.keys import Keys
from common.loglimit import RefusalLog
from common.transport import DataPublisher
from common.wire import VERSION, WireError, unpack_message

log = logging.getLogger(__name__)

HOLD, GO = "hold", "go"
STATES = (HOLD, GO)
REFRESH_SECONDS = 1.0
HOLD_TTL = 5.0
LOG_SECONDS = 30.0  # holds can come every env step under a slow learner: one log line per this many seconds
MAX_FLOW_BYTES = 1024


@dataclass(frozen=True)
class Flow:
    state: str
    inserts: int
    samples: int
    ratio: float


def encode_flow(state: str, inserts: int, samples: int, ratio: float) -> bytes:
    if state not in STATES:
        raise ValueError(f"flow state must be one of {STATES}, got {state!r}")
    msg = {
        "v": VERSION,
        "kind": "flow",
        "state": state,
        "inserts": int(inserts),
        "samples": int(samples),
        "ratio": float(ratio),
    }
    return msgpack.packb(msg, use_bin_type=True)


def _field(msg: dict[str, Any], name: str, types: tuple[type, ...]) -> Any:
    value = msg.get(name)
    if isinstance(value, bool) or not isinstance(value, types):
        raise WireError(f"flow field '{name}': expected {types[0].__name__}, got {type(value).__name__}")
    return value


def decode_flow(data: bytes) -> Flow:
    """Decode and validate a flow message; ``WireError`` names the field that is wrong."""
    msg = unpack_message(data, "flow", MAX_FLOW_BYTES)
    state = _field(msg, "state", (str,))
    if state not in STATES:
        raise WireError(f"flow field 'state': {state!r} is not one of {', '.join(STATES)}")
    inserts, samples = _field(msg, "inserts", (int,)), _field(msg, "samples", (int,))
    ratio = float(_field(msg, "ratio", (float, int)))
    if inserts < 0 or samples < 0 or not math.isfinite(ratio):
        raise WireError(f"flow counters out of range: inserts {inserts}, samples {samples}, ratio {ratio}")
    return Flow(state, inserts, samples, ratio)


class FlowPublisher:
    """The replay's side: ``update`` puts the state when it changed or ``REFRESH_SECONDS`` passed."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self._pub = DataPublisher(session, keys.flow, block=False)
        self.state = GO
        self.holds = 0
        self._last = self._logged = -math.inf

    def update(self, state: str, inserts: int, samples: int, ratio: float, now: float) -> None:
        if state == self.state and now - self._last < REFRESH_SECONDS:
            return
        if state == HOLD and self.state != HOLD:
            self.holds += 1
            if now - self._logged >= LOG_SECONDS:
                self._logged = now
                log.info(
                    "replay: actors held (%d holds so far; samples per insert %.2f: %d samples, %d inserts)",
                    self.holds,
                    ratio,
                    samples,
                    inserts,
                )
        self.state, self._last = state, now
        self._pub.put(encode_flow(state, inserts, samples, ratio))

    def close(self) -> None:
        self._pub.close()


class FlowGate:
    """The actor's side: the newest flow state, and ``wait`` while it says hold."""

    def __init__(self, session: zenoh.Session, keys: Keys, name: str) -> None:
        self.name = name
        self._lock = threading.Lock()
        self._flow: Flow | None = None
        self._since = -math.inf
        self.bad = 0
        self.refusals = RefusalLog(log, f"actor {name}: bad flow messages")
        self.held_s = 0.0
        self.holds = 0
        self._logged = -math.inf
        self._sub = session.declare_subscriber(keys.flow, self._on_flow)

    def _on_flow(self, sample: zenoh.Sample) -> None:
        try:
            flow = decode_flow(sample.payload.to_bytes())
        except WireError as exc:
            self.bad += 1
            self.refusals.warn("malformed", "actor %s: dropped a bad flow message: %s", self.name, exc)
            return
        with self._lock:
            self._flow, self._since = flow, time.monotonic()

    def held(self) -> Flow | None:
        """The hold in force now, or None (go, nothing heard, or a hold older than ``HOLD_TTL``)."""
        with self._lock:
            flow, since = self._flow, self._since
        if flow is None or flow.state != HOLD or time.monotonic() - since > HOLD_TTL:
            return None
        return flow

    def wait(self, stop: threading.Event, poll: float = 0.02) -> float:
        """Block while held (or until ``stop``); returns the seconds waited. Logs the hold, at most once
        per ``LOG_SECONDS``."""
        flow = self.held()
        if flow is None:
            return 0.0
        t0 = time.monotonic()
        self.holds += 1
        if t0 - self._logged >= LOG_SECONDS:
            self._logged = t0
            log.info(
                "actor %s: held by the replay's rate limiter (samples per insert %.2f; %d holds, %.1f s "
                "held so far): the learner is behind",
                self.name,
                flow.ratio,
                self.holds,
                self.held_s,
            )
        while not stop.is_set() and self.held() is not None:
            stop.wait(poll)
        waited = time.monotonic() - t0
        self.held_s += waited
        return waited

    def close(self) -> None:
        self._sub.undeclare()
        self.refusals.flush(force=True)
