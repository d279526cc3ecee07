"""Zenoh session helpers every role uses (docs/design.md §1, §3); ``asrse3 router`` is ``common.ops.router``.

- ``open_session(transport_cfg)`` opens a session in ``peer``, ``client`` or ``router`` mode with multicast
  scouting off and explicit endpoints. Peers on one host listen on ``tcp/127.0.0.1:0`` (a free loopback
  port) unless told otherwise and meet through ``connect`` endpoints plus gossip. Shared memory stays on with
  the pool raised to ``transport.shm_pool_mb`` (the 16 MiB default is too small for weights).
- ``DataPublisher``: RELIABLE + BLOCK publisher that waits on ``matching_status`` before its first put (a put
  right after open is silently lost until the route exists). ``Faults`` is a test hook that drops or
  duplicates outgoing puts on purpose.
- ``QueueSubscriber`` / ``QueueQueryable``: callbacks only hand the sample (key, bytes) or the query to a
  ``queue.Queue``, so a BLOCK sender is never stalled by a slow consumer (a stalled link closes after 5 s).
- ``LatestSubscriber``: keeps only the newest sample (RingChannel(1)), for weights.
- ``query_once(session, key, payload, timeout)``: one ``get``, the first ok reply's bytes (error replies, such
  as zenoh's own ``Timeout``, are no answer: None).
"""

from __future__ import annotations

import json
import logging
import queue
import random
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from common.errors import TransportError
from common.keys import Keys
from common.security import apply_client_security, apply_run_secret

log = logging.getLogger(__name__)

LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
ROUTER_DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def zenoh_config(transport_cfg: Any) -> zenoh.Config:
    """The zenoh ``Config`` for a ``TransportConfig`` (mode, endpoints, no multicast, shared memory)."""
    mode = transport_cfg.mode
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"transport.mode must be peer, client or router, got {mode!r}")
    if mode == "client" and not transport_cfg.connect:
        raise ValueError("transport.connect: client mode needs at least one router endpoint")
    listen = list(transport_cfg.listen)
    if not listen and mode != "client":
        listen = [LOOPBACK_ANY_PORT if mode == "peer" else ROUTER_DEFAULT_LISTEN]
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(transport_cfg.connect)))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(bool(transport_cfg.shared_memory)))
    if transport_cfg.shared_memory:
        pool = int(transport_cfg.shm_pool_mb) * 1024 * 1024
        conf.insert_json5("transport/shared_memory/transport_optimization/pool_size", str(pool))
    if transport_cfg.security.enabled:
        apply_client_security(conf, transport_cfg)  # TLS, mutual TLS, user/password (docs/security.md)
    elif getattr(transport_cfg, "run_secret", ""):
        apply_run_secret(conf, transport_cfg.run_secret)  # `asrse3 train`'s per-run user/password
    return conf


def open_session(transport_cfg: Any) -> zenoh.Session:
    """Open a zenoh session for this process (see the module docstring for the settings); a ``TransportError``
    names the endpoints when zenoh refuses them (a port in use, a malformed endpoint)."""
    conf = zenoh_config(transport_cfg)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise TransportError(
            f"cannot open a zenoh {transport_cfg.mode} session (listen {list(transport_cfg.listen)}, connect "
            f"{list(transport_cfg.connect)}): {exc}; check transport.listen / transport.connect"
        ) from exc


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now (for a loopback listen endpoint)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Faults:
    """Test hook: drop or duplicate outgoing puts with the given probabilities (seeded, reproducible)."""

    drop: float = 0.0
    duplicate: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)
        self.dropped = 0
        self.duplicated = 0

    def copies(self) -> int:
        """How many times the next message goes out: 0 (dropped), 1 or 2 (duplicated)."""
        r = self._rng.random()
        if r < self.drop:
            self.dropped += 1
            return 0
        if r < self.drop + self.duplicate:
            self.duplicated += 1
            return 2
        return 1


class DataPublisher:
    """A RELIABLE publisher (BLOCK by default) that waits for a matching subscriber before its first put."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        block: bool = True,
        faults: Faults | None = None,
    ) -> None:
        self.key = key
        self.faults = faults
        self._pub = session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE,
        )

    @property
    def matched(self) -> bool:
        """A subscriber matches the key (``MatchingStatus`` itself is always truthy: read ``.matching``)."""
        return self._pub.matching_status.matching

    def wait_matched(self, timeout: float) -> bool:
        """Wait until a subscriber matches the key (True) or ``timeout`` seconds pass (False)."""
        deadline = time.monotonic() + timeout
        while not self.matched:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    def put(self, payload: bytes) -> None:
        for _ in range(self.faults.copies() if self.faults else 1):
            self._pub.put(bytes(payload))

    def close(self) -> None:
        self._pub.undeclare()


class QueueSubscriber:
    """A subscriber whose callback only enqueues ``(key, payload bytes)``; consume with ``get``/``drain``."""

    def __init__(self, session: zenoh.Session, key: str, maxsize: int = 0) -> None:
        self.queue: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize)
        self.overflow = 0
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self.queue.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            self.overflow += 1

    def get(self, timeout: float | None = None) -> tuple[str, bytes] | None:
        try:
            return self.queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def drain(self, limit: int) -> list[tuple[str, bytes]]:
        """Up to ``limit`` queued samples without waiting."""
        out = []
        while len(out) < limit:
            try:
                out.append(self.queue.get_nowait())
            except queue.Empty:
                break
        return out

    def close(self) -> None:
        self._sub.undeclare()


class LatestSubscriber:
    """Keeps only the newest sample on ``key`` (RingChannel(1)); ``take`` returns its bytes or None."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(1))

    def take(self) -> bytes | None:
        sample = self._sub.try_recv()
        return None if sample is None else sample.payload.to_bytes()

    def close(self) -> None:
        self._sub.undeclare()


class QueueQueryable:
    """A queryable whose callback only enqueues the ``zenoh.Query``; reply from any thread with ``reply``."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.key = key
        self.queue: queue.Queue[zenoh.Query] = queue.Queue()
        self._q = session.declare_queryable(key, self.queue.put_nowait)

    def get(self, timeout: float | None = None) -> zenoh.Query | None:
        try:
            return self.queue.get(timeout=timeout)
        except queue.Empty:
            return None

    @staticmethod
    def payload(query: zenoh.Query) -> bytes:
        return b"" if query.payload is None else query.payload.to_bytes()

    @staticmethod
    def reply(query: zenoh.Query, payload: bytes) -> None:
        """Send the reply and finish the query (dropping it tells the asker no more replies come)."""
        query.reply(query.key_expr, bytes(payload))
        query.drop()

    def close(self) -> None:
        self._q.undeclare()


def query_once(session: zenoh.Session, key: str, payload: bytes | None, timeout: float) -> bytes | None:
    """Send one query; the payload of the first ok reply, or None: no reply in time, or only error replies
    (zenoh itself answers a query that timed out with the error payload ``b"Timeout"``, which is no answer)."""
    for reply in session.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        log.debug("query %s: error reply %r", key, reply.err.payload.to_bytes()[:200])
    return None


def declare_alive(session: zenoh.Session, keys: Keys, role: str, ident: str | int) -> zenoh.LivelinessToken:
    """The liveliness token ``alive/<role>/<id>``; it vanishes when the process (session) dies."""
    return session.liveliness().declare_token(keys.alive(role, ident))


_STALLED = threading.Event()  # a close_within in this process gave up on its session


def close_stalled() -> bool:
    """Whether a ``close_within`` in this process gave up: a normal interpreter exit would block on it."""
    return _STALLED.is_set()


def close_within(session: zenoh.Session, seconds: float) -> bool:
    """Close ``session`` on a helper thread, waiting at most ``seconds``; False when it did not close in time.

    zenoh 1.10's close can deadlock: a router closing while clients still push BLOCK traffic through it was
    seen waiting forever on a transport lock (``TransportUnicastUniversal::delete``) that its rx tasks hold,
    and more often giving up after 10 s with ``ZError: close operation timed out``.
    """
    closed = threading.Event()

    def close() -> None:
        try:
            session.close()
            closed.set()
        except zenoh.ZError as exc:
            log.warning("zenoh session close failed: %s", exc)

    threading.Thread(target=close, name="zenoh-close", daemon=True).start()
    if closed.wait(seconds):
        return True
    _STALLED.set()
    return False
