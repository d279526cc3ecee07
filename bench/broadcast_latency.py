"""Weight broadcast latency, learner publish → applied at an actor, over real Zenoh on one host.

    python bench/broadcast_latency.py [--sizes compact paper] [--repeats 30] [--transports shm tcp]

A publisher (the learner's side: ``encode_weights`` + RELIABLE/BLOCK put on ``weights``) and an actor process
(``LatestSubscriber`` RingChannel(1) + ``LearnedPolicy.apply``: decode, checksum, arch check, load) meet on
loopback. Per version the actor reports when it took the message and when the weights were in its nets;
CLOCK_MONOTONIC is system-wide, so the two processes' times compare. The actor polls every millisecond: in
the real loop a message also waits for the env step in progress (tens of ms), which is not counted here.
Prints p50/p99 of encode, put → taken, apply, and publish → applied per net size and transport (shared
memory vs plain TCP, the baseline), and writes bench/out/broadcast_latency.json.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from multiprocessing.queues import Queue
from multiprocessing.synchronize import Event

import numpy as np
from report import print_machine, write_json

from common.config import TransportConfig
from common.ops.supervisor import free_port


def _transport(shm: bool, listen: str = "", connect: str = "") -> TransportConfig:
    return TransportConfig(
        listen=[listen] if listen else [],
        connect=[connect] if connect else [],
        shared_memory=shm,
        shm_pool_mb=512,
    )


def _overrides(size: str) -> list[str]:
    return [f"model.size={size}", "learner.device=cpu", "run.name=bench-broadcast"]


def _actor(size: str, shm: bool, endpoint: str, repeats: int, ready: Event, out: Queue) -> None:
    """The receiving actor: apply every version it sees until the last, report (version, taken, applied)."""
    from actor.policy import LearnedPolicy
    from common.config import load_config
    from common.keys import Keys
    from common.transport import LatestSubscriber, open_session

    cfg = load_config(None, _overrides(size))
    policy = LearnedPolicy(cfg)
    session = open_session(_transport(shm, connect=endpoint))
    sub = LatestSubscriber(session, Keys(cfg.run.name).weights)
    ready.set()
    results = []
    deadline = time.monotonic() + 60 + repeats * 5.0
    while policy.version < repeats and time.monotonic() < deadline:
        data = sub.take()
        if data is None:
            time.sleep(0.001)
            continue
        taken = time.monotonic()
        policy.apply(data)
        results.append((policy.version, taken, time.monotonic()))
    out.put(results)
    sub.close()
    session.close()


def bench(size: str, shm: bool, repeats: int, interval: float, dtype: str = "fp32") -> dict:
    from common.config import load_config
    from common.keys import Keys
    from common.transport import DataPublisher, open_session
    from common.wire import encode_weights
    from learner.agent import QActing

    cfg = load_config(None, _overrides(size))
    learner = QActing(cfg, device="cpu")
    tensors = learner.weights()
    if dtype == "fp16":  # half the bytes; the actor's fp32 parameters take the rounded values
        tensors = {k: v.astype(np.float16) if v.dtype == np.float32 else v for k, v in tensors.items()}
    params = int(sum(t.size for t in tensors.values()))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(_transport(shm, listen=endpoint))
    ctx = mp.get_context("spawn")
    ready, out = ctx.Event(), ctx.Queue()
    proc = ctx.Process(target=_actor, args=(size, shm, endpoint, repeats, ready, out))
    proc.start()
    ready.wait(120)
    pub = DataPublisher(session, Keys(cfg.run.name).weights)
    pub.wait_matched(30)
    sent, encode_s, nbytes = {}, [], 0
    for version in range(1, repeats + 1):
        t0 = time.monotonic()
        data = encode_weights(version, version * 100, learner.arch, tensors, bf16=dtype == "bf16")
        t1 = time.monotonic()
        pub.put(data)
        sent[version] = t1
        encode_s.append(t1 - t0)
        nbytes = len(data)
        time.sleep(interval)
    results = out.get(timeout=120)
    proc.join(30)
    pub.close()
    session.close()
    got = [(v, taken - sent[v], applied - taken, applied - sent[v]) for v, taken, applied in results]
    arr = np.array([g[1:] for g in got], dtype=np.float64) * 1e3

    def pct(col: np.ndarray) -> dict:
        return {"p50_ms": float(np.percentile(col, 50)), "p99_ms": float(np.percentile(col, 99))}

    return {
        "size": size,
        "transport": "shm" if shm else "tcp",
        "dtype": dtype,
        "params": params,
        "message_mb": nbytes / 1e6,
        "sent": repeats,
        "applied": len(got),
        "encode": pct(np.array(encode_s) * 1e3),
        "transfer": pct(arr[:, 0]),
        "apply": pct(arr[:, 1]),
        "publish_to_applied": pct(arr[:, 2]),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", nargs="+", default=["compact", "paper"], choices=("compact", "paper"))
    ap.add_argument("--transports", nargs="+", default=["shm", "tcp"], choices=("shm", "tcp"))
    ap.add_argument(
        "--dtypes", nargs="+", default=["fp32"], choices=("fp32", "fp16", "bf16"), help="tensor precision"
    )
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--interval", type=float, default=0.0, help="seconds between versions (default: auto)")
    args = ap.parse_args(argv)
    info = print_machine()
    rows = []
    for size in args.sizes:
        for transport, dtype in ((t, d) for t in args.transports for d in args.dtypes):
            interval = args.interval or (0.2 if size == "compact" else 1.5)
            rows.append(bench(size, transport == "shm", args.repeats, interval, dtype))
            r = rows[-1]
            print(
                f"{r['size']:>8} {r['transport']:>4} {r['dtype']} {r['params'] / 1e6:7.2f} M params "
                f"{r['message_mb']:7.1f} MB  "
                f"applied {r['applied']}/{r['sent']}  encode p50 {r['encode']['p50_ms']:7.1f} ms  "
                f"transfer p50 {r['transfer']['p50_ms']:7.1f} / p99 {r['transfer']['p99_ms']:7.1f} ms  "
                f"apply p50 {r['apply']['p50_ms']:7.1f} ms  "
                f"publish→applied p50 {r['publish_to_applied']['p50_ms']:7.1f} / "
                f"p99 {r['publish_to_applied']['p99_ms']:7.1f} ms",
                flush=True,
            )
    write_json("broadcast_latency.json", {"rows": rows}, info)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
