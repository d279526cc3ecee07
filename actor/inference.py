"""The inference role, ``asrse3 inference`` (docs/inference.md): the greedy chain for remote-mode actors, batched.

    server = InferenceServer(cfg, "0")     # its session, queryable, weights feed and liveliness token
    server.run()                          # until stopped: SIGTERM/SIGINT (the CLI), a ``control`` stop

SEED RL's split: actors send observations, this process holds the networks and answers with actions.

- Requests arrive on the queryable ``act/<id>``; the callback only timestamps and enqueues them. A batch
  closes at ``inference.max_batch`` requests or ``inference.max_wait_ms`` after its first request arrived;
  the batch runs as one greedy-chain forward pass (``learner.agent.QActing.act``, ε = 0) on
  ``inference.device`` in ``learner.precision`` — the local actor's chain and precision, so a remote action
  equals the local one for the same weights and observation. ε stays with the actor.
- Every reply carries the policy version that chose it and the batch size; Q-maps only when asked.
  A malformed request gets an ``error`` reply (``bad_request``) and costs no other request its answer;
  before the first ``selfplay``-phase weights every request gets ``no_weights`` (actors wait and ask again).
- Weights come as to an actor, through its ``WeightsClient`` and weights gate (``actor.weights``): the
  newest broadcast on ``weights`` (RingChannel(1)), ``weights/latest`` until self-play weights are held;
  another run's weights are refused, and a broadcast far ahead of the learner's confirmed version or with
  another run identity is checked with the learner first. A background thread receives, decodes and gates
  them; the serving loop swaps them in between two batches, never during a forward pass.
- Presence: the liveliness token ``alive/inference/<id>``, which remote actors watch to pick a server and
  to fail over. Stats on ``stats/inference/<id>`` every ``STATS_SECONDS``: requests, batches, batching factor
  (requests per forward pass), wait and service latency p50/p99, weights version.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from actor.policy import ArchitectureMismatch, LearnedPolicy
from actor.weights import WEIGHTS_QUERY_TIMEOUT, WeightsClient
from common.act_wire import (
    ActRequest,
    decode_act_request,
    encode_act_reply,
    encode_error,
    request_id_of,
)
from common.cli import command, load_args_config, role_parser
from common.config import Config
from common.errors import UsageError
from common.framing import replace_file
from common.keys import Keys, check_chunk
from common.loglimit import RefusalLog
from common.rundir import RunDir
from common.runtime import Periodic, RoleRuntime, Service, Stop, run_role
from common.wire import Weights, WireError, WireSpec

log = logging.getLogger(__name__)

STATS_SECONDS = 2.0
POLL_SECONDS = 0.1
LATENCY_WINDOW = 4096


@dataclass
class Pending:
    """One request waiting in the queue: when it arrived and the zenoh query to answer."""

    arrived: float
    query: Any


@dataclass
class ServerCounters:
    """What the server did; the test and the stats message read it."""

    requests: int = 0
    batches: int = 0
    bad_requests: int = 0
    no_weights: int = 0
    bad_weights: int = 0
    weights_applied: int = 0
    batch_sizes: list[int] = field(default_factory=list)
    waits_ms: list[float] = field(default_factory=list)  # first arrival → batch closed
    service_ms: list[float] = field(default_factory=list)  # arrival → reply sent, per request

    def record_batch(self, size: int, wait_ms: float) -> None:
        """A batch about to be answered (counted before its replies go out, so a reader sees it)."""
        self.batches += 1
        self.requests += size
        self._keep(self.batch_sizes, [size])
        self._keep(self.waits_ms, [wait_ms])

    def record_service(self, service_ms: list[float]) -> None:
        self._keep(self.service_ms, service_ms)

    @staticmethod
    def _keep(values: list, new: list) -> None:
        values.extend(new)
        del values[:-LATENCY_WINDOW]

    def summary(self) -> dict[str, float]:
        def pct(values: list[float], q: float) -> float:
            return float(np.percentile(values, q)) if values else 0.0

        return {
            "requests": self.requests,
            "batches": self.batches,
            "batching_factor": self.requests / max(self.batches, 1),
            "bad_requests": self.bad_requests,
            "no_weights": self.no_weights,
            "bad_weights": self.bad_weights,
            "wait_ms_p50": pct(self.waits_ms, 50),
            "wait_ms_p99": pct(self.waits_ms, 99),
            "service_ms_p50": pct(self.service_ms, 50),
            "service_ms_p99": pct(self.service_ms, 99),
        }


class BatchQueue:
    """Timestamped requests from the queryable callback; ``next_batch`` applies the closing rule."""

    def __init__(self, max_batch: int, max_wait_s: float) -> None:
        self.max_batch, self.max_wait_s = max_batch, max_wait_s
        self._queue: queue.Queue[Pending] = queue.Queue()

    def put(self, query: Any) -> None:
        """The zenoh callback: never blocks."""
        self._queue.put_nowait(Pending(time.monotonic(), query))

    def next_batch(self, poll_s: float = POLL_SECONDS) -> tuple[list[Pending], float]:
        """Up to ``max_batch`` requests, closed ``max_wait_s`` after the first one arrived (or at once when
        the batch is full); ([], 0) when none came within ``poll_s``. Also returns how long the first one waited
        (ms)."""
        try:
            first = self._queue.get(timeout=poll_s)
        except queue.Empty:
            return [], 0.0
        batch, deadline = [first], first.arrived + self.max_wait_s
        while len(batch) < self.max_batch:
            remaining = deadline - time.monotonic()
            try:
                batch.append(
                    self._queue.get(timeout=remaining) if remaining > 0 else self._queue.get_nowait()
                )
            except queue.Empty:
                break
        return batch, (time.monotonic() - first.arrived) * 1e3


class BatchedPolicy(LearnedPolicy):
    """The actor's greedy chain and weights rule (``actor.policy.LearnedPolicy``) on the server's device
    (``inference.device``), acting on a batch of requests in one forward pass."""

    def __init__(self, cfg: Config, device: str | None = None) -> None:
        super().__init__(cfg, threads=None, device=device or cfg.inference.device)

    @property
    def ready(self) -> bool:
        """Self-play weights are held: actors may act with them (pretraining snapshots are not served)."""
        return self.has_weights and self.phase == "selfplay"

    def act_batch(self, requests: list[ActRequest]) -> tuple[np.ndarray, list[np.ndarray]]:
        """Greedy actions (B, n) and Q-values of a batch of requests in one forward pass, under the run's
        ``agent.action_mask`` (the chain masks q1 from each request's heightmap, as the local actor's does)."""
        result = self.chain.act([r.obs for r in requests])
        return result.actions, result.q_values


class StagedWeights:
    """What the feed thread's ``WeightsClient`` applies: decoded weights the actor's gate let through
    (``actor.weights``), held for the serving loop, which loads them between two batches."""

    def __init__(self, arch: str) -> None:
        self.arch = arch
        self.version = self.step = 0
        self.phase = ""
        self._lock = threading.Lock()
        self._staged: tuple[Weights, bool] | None = None

    @property
    def has_weights(self) -> bool:
        return self.version > 0

    def apply_weights(self, weights: Weights, force: bool = False) -> bool:
        """Stage ``weights`` when newer than the staged ones, or ``force`` (the learner's own answer)."""
        if weights.arch != self.arch:
            raise ArchitectureMismatch(
                f"weights (version {weights.version}) are for architecture {weights.arch!r}, this inference "
                f"server's networks are {self.arch!r}: run it with the learner's model and env config"
            )
        if weights.version <= self.version and not force:
            return False
        with self._lock:
            staged_force = self._staged is not None and self._staged[1]
            self._staged = (weights, force or staged_force)
        self.version, self.step, self.phase = weights.version, weights.step, weights.phase
        return True

    def take(self) -> tuple[Weights, bool] | None:
        """The newest staged weights and whether they must replace the held ones whatever their version."""
        with self._lock:
            staged, self._staged = self._staged, None
        return staged


class WeightsFeed:
    """Receives, decodes and gates weights off the serving thread, as an actor does (``actor.service
    .WeightsClient``: ``weights/latest`` until self-play weights are held, then the newest broadcast; another
    run's weights are refused, a broadcast far ahead of the learner's confirmed version is checked with the
    learner first); ``take`` hands over the newest ones."""

    def __init__(self, session: Any, keys: Keys, arch: str, name: str) -> None:
        self.staged = StagedWeights(arch)
        self._stop = Stop()
        self.client = WeightsClient(session, keys, self.staged, self._stop, name)  # type: ignore[arg-type]
        self._thread = threading.Thread(target=self._run, name="inference-weights", daemon=True)
        self._thread.start()

    @property
    def refused(self) -> int:
        return self.client.refused

    def _run(self) -> None:
        while not self._stop.is_set():
            self.client.update(wait=not self.client.ready)
            self._stop.wait(0.05)

    def take(self) -> tuple[Weights, bool] | None:
        return self.staged.take()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=WEIGHTS_QUERY_TIMEOUT + 1.0)
        self.client.close()


class InferenceServer(Service):
    """One inference server, a role on the shared runtime (``common.runtime``): ``run`` serves ``act/<id>``
    until stopped (SIGTERM/SIGINT, a ``control`` stop, or ``stop`` set) and returns its summary."""

    def __init__(
        self,
        cfg: Config,
        server_id: str,
        device: str | None = None,
        *,
        stop: Stop | None = None,
        session: Any = None,
        run_dir: RunDir | None = None,
    ) -> None:
        self.cfg, self.id = cfg, check_chunk(str(server_id), "inference server id")
        self.spec = WireSpec.from_config(cfg)
        self.policy = BatchedPolicy(cfg, device)
        self.queue = BatchQueue(cfg.inference.max_batch, cfg.inference.max_wait_ms / 1e3)
        self.counters = ServerCounters()
        self.refusals = RefusalLog(log, f"inference {self.id}: refused requests")
        self.run_dir = run_dir
        self.runtime = rt = RoleRuntime(cfg, "inference", self.id, stop=stop, session=session)
        self.keys = rt.keys
        with rt.guard():
            act = rt.session.declare_queryable(self.keys.act(self.id), self.queue.put)
            rt.push(act, "undeclare")
            self.feed = rt.enter(WeightsFeed(rt.session, self.keys, self.policy.arch, f"inference/{self.id}"))
            rt.announce()

    def serve(self, batch: list[Pending], wait_ms: float = 0.0) -> None:
        """Answer one closed batch: refusals first, then one forward pass for the well-formed requests."""
        good: list[tuple[Pending, ActRequest]] = []
        for item in batch:
            data = b"" if item.query.payload is None else item.query.payload.to_bytes()
            try:
                good.append((item, decode_act_request(data, self.spec)))
            except WireError as exc:
                self.counters.bad_requests += 1
                self.refusals.warn(
                    "bad_request", "inference %s: refused a malformed request: %s", self.id, exc
                )
                self._reply(item.query, encode_error(request_id_of(data), "bad_request", str(exc)))
        if not good:
            return
        if not self.policy.ready:
            self.counters.no_weights += len(good)
            why = "no self-play weights yet (the learner is pretraining or not up); ask again"
            for item, req in good:
                self._reply(item.query, encode_error(req.request, "no_weights", why))
            return
        actions, qs = self.policy.act_batch([req for _, req in good])
        version, size, done = self.policy.version, len(good), []
        self.counters.record_batch(size, wait_ms)
        for i, (item, req) in enumerate(good):
            q = [q[i] for q in qs] if req.q_values else None
            self._reply(item.query, encode_act_reply(req.request, self.id, actions[i], version, size, q))
            done.append((time.monotonic() - item.arrived) * 1e3)
        self.counters.record_service(done)

    @staticmethod
    def _reply(query: Any, payload: bytes) -> None:
        query.reply(query.key_expr, payload)
        query.drop()

    def _apply_weights(self, feed: WeightsFeed) -> None:
        staged = feed.take()
        if staged is None:
            return
        weights, force = staged
        try:
            if self.policy.apply_weights(weights, force):
                self.counters.weights_applied += 1
                log.debug("inference %s: weights version %d", self.id, weights.version)
        except ArchitectureMismatch as exc:
            self.counters.bad_weights += 1
            log.error("inference %s: refused weights: %s", self.id, exc)

    def run(self) -> dict[str, Any]:
        """Serve until stopped, close everything; the summary (the counters' and ``outcome``), also left in
        the run folder as ``inference-<id>.json`` when there is one."""
        log.info(
            "inference %s serving %s on %s (max_batch %d, max_wait %.1f ms)",
            self.id,
            self.keys.act(self.id),
            self.policy.chain.device,
            self.cfg.inference.max_batch,
            self.cfg.inference.max_wait_ms,
        )
        stats = Periodic(STATS_SECONDS)
        with self:
            while not self.stop.is_set():
                self._apply_weights(self.feed)
                batch, wait_ms = self.queue.next_batch()
                if batch:
                    self.serve(batch, wait_ms)
                if stats.due():
                    self.runtime.publish_stats(self.stats())
                    self.refusals.flush()
            self.refusals.flush(force=True)
        summary = {"outcome": self.runtime.outcome(finished=False), **self.stats()}
        if self.run_dir is not None:
            replace_file(
                self.run_dir.create().inference_summary(self.id), json.dumps(summary, indent=1).encode()
            )
        return summary

    def stats(self) -> dict[str, Any]:
        return self.counters.summary() | {
            "weights_refused": self.feed.refused,  # the decoder or the gate said no
            "policy_version": self.policy.version,
            "device": str(self.policy.chain.device),
        }


def _server(cfg: Config, args: Any, stop: Stop) -> InferenceServer:
    """The server the CLI runs; a bad id or device is one line (``UsageError``), as a bad config key is."""
    run_dir = RunDir(args.run_dir) if args.run_dir else None
    try:
        return InferenceServer(cfg, args.id, args.device, stop=stop, run_dir=run_dir)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc


@command("asrse3 inference")
def inference_main(argv: list[str] | None = None) -> int:
    """``asrse3 inference --config C [--set K=V] [--id I] [--device D] [--threads N] [--run-dir D]``."""
    ap = role_parser(
        "asrse3 inference",
        "batched greedy-chain server for remote actors (docs/inference.md)",
        run_dir_help="run folder; the server leaves inference-<id>.json there at exit",
    )
    ap.add_argument("--id", default="0", help="server id, one key chunk (several servers: distinct ids)")
    ap.add_argument("--device", choices=("auto", "cpu", "cuda"), help="default: inference.device")
    ap.add_argument(
        "--threads", type=int, help="torch intra-op threads (default: inference.threads; 0: torch's)"
    )
    args = ap.parse_args(argv)
    cfg = load_args_config(args)
    threads = cfg.inference.threads if args.threads is None else args.threads
    if threads > 0:
        torch.set_num_threads(threads)
    return run_role(lambda stop: _server(cfg, args, stop), args.json)
