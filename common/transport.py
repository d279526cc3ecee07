"""Zenoh session helpers every role uses, and ``asrse3 router`` (docs/design.md §1, §3).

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
- ``request_batch(session, keys, spec, batch_size, phase, timeout)``: ask the replay's ``sample`` queryable;
  returns a ``wire.BatchMessage``, a ``wire.Retry`` (replay not ready, rate limited) or None (no reply).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import random
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from common.cli import command
from common.errors import TransportError
from common.keys import Keys
from common.security import apply_client_security
from common.wire import BatchMessage, Retry, WireSpec, decode_sample_reply, encode_sample_request

log = logging.getLogger(__name__)

LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
ROUTER_DEFAULT_LISTEN = "tcp/0.0.0.0:7447"
ROUTER_CLOSE_SECONDS = 5.0  # SIGTERM to exit stays under this plus the 0.5 s stop poll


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


def request_batch(
    session: zenoh.Session, keys: Keys, spec: WireSpec, batch_size: int, phase: str, timeout: float = 5.0
) -> BatchMessage | Retry | None:
    """Ask the replay for one batch; None when the replay did not answer within ``timeout``."""
    data = query_once(session, keys.sample, encode_sample_request(batch_size, phase), timeout)
    return None if data is None else decode_sample_reply(data, spec)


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


def _open_router_file(path: str) -> zenoh.Session:
    try:
        return zenoh.open(zenoh.Config.from_file(path))
    except zenoh.ZError as exc:
        raise TransportError(f"cannot start a router from the Zenoh config {path}: {exc}") from exc


@command("asrse3 router")
def router_main(argv: list[str] | None = None) -> int:
    """``asrse3 router --listen tcp/0.0.0.0:7447 [--connect E ...]``: a Zenoh router in this process."""
    from common.config import TransportConfig
    from common.runtime import Stop, install_stop_signals, setup_logging

    parser = argparse.ArgumentParser(prog="asrse3 router", description="run a Zenoh router in-process")
    parser.add_argument(
        "--listen", action="append", default=[], help=f"endpoint (default {ROUTER_DEFAULT_LISTEN})"
    )
    parser.add_argument("--connect", action="append", default=[], help="another router's endpoint")
    parser.add_argument("--no-shm", action="store_true", help="turn shared memory off")
    parser.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a Zenoh json5 config instead of the options above, e.g. the secure router's router.json5 "
        "from `asrse3 certs` (docs/security.md)",
    )
    args = parser.parse_args(argv)
    tcfg = TransportConfig(
        mode="router",
        listen=args.listen or [ROUTER_DEFAULT_LISTEN],
        connect=args.connect,
        shared_memory=not args.no_shm,
    )
    setup_logging()
    stop = install_stop_signals(Stop())
    session = _open_router_file(args.zenoh_config) if args.zenoh_config else open_session(tcfg)
    where = f"as configured in {args.zenoh_config}" if args.zenoh_config else ", ".join(tcfg.listen)
    log.info("zenoh router %s listening on %s", session.zid(), where)
    while not stop.wait(0.5):
        pass
    code = stop.outcome.exit_code
    if not close_within(session, ROUTER_CLOSE_SECONDS):
        # A router holds no state, so leaving without the close loses nothing; the normal interpreter exit
        # would drop the session again and block on the same lock.
        log.warning(
            "zenoh router: the session did not close within %.0f s (zenoh's close stalls while clients still "
            "send through the router); exiting without it (%s)",
            ROUTER_CLOSE_SECONDS,
            stop.reason,
        )
        logging.shutdown()
        os._exit(code)
    log.info("zenoh router stopped (%s)", stop.reason)
    return code
