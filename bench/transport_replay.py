"""Transport + replay benchmark: ingest rate vs publisher count, sample latency under load, RSS at 150k.

    python bench/transport_replay.py [--seconds 5] [--publishers 1 2 4 8 16] [--rss-transitions 150000]

1. Starts ``asrse3 replay`` as a subprocess on a loopback port, then for each publisher count runs that many
   synthetic publisher processes (no physics; each a ``TransitionSender`` sending 5-step episodes as fast as
   acks allow) for ``--seconds``, while this process requests batches of 32 and times each request.
   Reports transitions/s ingested (accepted by the replay, durable and acked) and p50 / p95 sample latency.
2. Fills a ``ReplayStorage`` in this process with 50k expert + 100k self-play transitions (5-step episodes,
   random heights, so every page is touched) and reports the resident memory it added, next to what
   storing obs and next_obs as float32 without sharing frames would take.
3. Wire sizes of one transition: float32, float16, float16 + zstd.

Prints a table and writes JSON to bench/out/transport_replay.json (machine, versions, numbers).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
import zenoh
from report import OUT, print_machine, write_json

from actor.outbox import TransitionSender
from common.config import TransportConfig, load_config
from common.keys import Keys
from common.ops.supervisor import free_port
from common.transition import Observation, Transition
from common.transport import QueueSubscriber, open_session
from common.wire import BatchMessage, WireSpec, decode_stats, encode_transition
from learner.batches import request_batch
from replay.storage import ReplayStorage

SPEC = WireSpec.from_config(load_config(None))
EPISODE = 5


def rss_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def episode(rng: np.random.Generator, expert: bool = False) -> list[Transition]:
    """A 5-step episode with a realistic scene: a floor with a few blocks (so float16 and zstd apply)."""
    frames = []
    for _ in range(EPISODE + 1):
        hm = np.zeros(SPEC.heightmap_shape, np.float32)
        for _ in range(3):
            x, y = rng.integers(5, 80, 2)
            hm[x : x + 10, y : y + 10] = rng.uniform(0.02, 0.12)
        frames.append(Observation(hm, rng.uniform(0, 0.05, SPEC.in_hand_shape).astype(np.float32), False))
    return [
        Transition(
            frames[t], np.array([t, t, t % 8]), 0.0, t == EPISODE - 1, frames[t + 1], EPISODE - t, expert
        )
        for t in range(EPISODE)
    ]


def publisher(port: int, run: str, ident: int, go, stop, out) -> None:
    session = open_session(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"]))
    sender = TransitionSender(session, Keys(run), f"bench{ident}", int(time.time()), outbox_size=1024)
    eps = [episode(np.random.default_rng(ident * 100 + i)) for i in range(4)]
    out.put(("ready", ident))
    go.wait()
    sent, e = 0, 0
    while not stop.is_set():
        for t, tr in enumerate(eps[e % len(eps)]):
            sender.send(tr, episode=e, t=t)
            sent += 1
        e += 1
    sender.flush(timeout=30.0)
    out.put(("done", sent, sender.unacked))
    sender.close()
    session.close()


def replay_stats(sub: QueueSubscriber, timeout: float = 5.0) -> dict:
    sub.drain(10_000)
    item = sub.get(timeout=timeout)
    if item is None:
        raise RuntimeError("no stats from the replay")
    return decode_stats(item[1]).data


def start_replay(port: int, run: str) -> subprocess.Popen:
    """``asrse3 replay`` listening on ``port`` in a temporary folder, rate limiter out of the way."""
    tmp = Path(tempfile.mkdtemp(prefix="asrse3-bench-"))
    cfg = {
        "run": {"name": run},
        "transport": {"listen": [f"tcp/127.0.0.1:{port}"]},
        "replay": {
            "storage_dir": str(tmp / "replay"),
            "min_size": 32,
            "samples_per_insert": 1e6,
            "sender_messages_per_s": 0,  # flat-out publishers: per-sender admission out of the way too
            "sender_bytes_per_s": 0,
        },
    }
    (tmp / "run.yaml").write_text(yaml.safe_dump(cfg))
    log = (tmp / "replay.log").open("w")
    return subprocess.Popen(
        [sys.executable, "-m", "common.cli", "replay", "--config", str(tmp / "run.yaml")],
        stdout=log,
        stderr=log,
    )


def ingest_row(
    session: zenoh.Session, stats_sub: QueueSubscriber, port: int, run: str, n: int, seconds: float
) -> dict:
    """``n`` publisher processes flat out for ``seconds`` while this process samples batches of 32."""
    keys = Keys(run)
    ctx = mp.get_context("spawn")
    out, go, stop = ctx.Queue(), ctx.Event(), ctx.Event()
    procs = [ctx.Process(target=publisher, args=(port, run, i, go, stop, out)) for i in range(n)]
    for p in procs:
        p.start()
    for _ in procs:
        out.get(timeout=300)  # every publisher connected and ready
    go.set()
    time.sleep(0.5)  # past the start-up transient
    before = replay_stats(stats_sub)["inserted"]["selfplay"]
    t0 = time.monotonic()
    latencies = []
    while time.monotonic() < t0 + seconds:
        q0 = time.perf_counter()
        reply = request_batch(session, keys, SPEC, 32, "selfplay", timeout=5.0)
        if isinstance(reply, BatchMessage):
            latencies.append(time.perf_counter() - q0)
        else:
            time.sleep(0.01)
    after = replay_stats(stats_sub)["inserted"]["selfplay"]
    dt = time.monotonic() - t0
    stop.set()
    results = [out.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=30)
    lat = np.asarray(latencies) * 1e3
    return {
        "publishers": n,
        "ingested_per_s": (after - before) / dt,
        "sent": sum(r[1] for r in results),
        "unacked_after_flush": sum(r[2] for r in results),
        "sample_batches": len(latencies),
        "sample_ms_p50": float(np.percentile(lat, 50)) if len(lat) else None,
        "sample_ms_p95": float(np.percentile(lat, 95)) if len(lat) else None,
    }


def bench_ingest(counts: list[int], seconds: float) -> list[dict]:
    port = free_port()
    run = f"bench{port}"
    proc = start_replay(port, run)
    session = open_session(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"]))
    stats_sub = QueueSubscriber(session, Keys(run).stats("replay", 0))
    rows = []
    try:
        replay_stats(stats_sub, timeout=30.0)
        for n in counts:
            rows.append(ingest_row(session, stats_sub, port, run, n, seconds))
            print(
                f"publishers {n:2d}: {rows[-1]['ingested_per_s']:8.0f} transitions/s ingested, "
                f"sample(32) p50 {rows[-1]['sample_ms_p50'] or float('nan'):.2f} ms "
                f"p95 {rows[-1]['sample_ms_p95'] or float('nan'):.2f} ms ({rows[-1]['sample_batches']} batches)",
                flush=True,
            )
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        session.close()
    return rows


def bench_rss(total: int) -> dict:
    rng = np.random.default_rng(0)
    n_expert = total // 3
    base = rss_bytes()
    storage = ReplayStorage(
        SPEC, selfplay_capacity=total - n_expert, expert_fraction=0.5, expert_capacity=n_expert
    )
    pool = [episode(rng) for _ in range(20)]
    t0 = time.perf_counter()
    for i in range(total // EPISODE):
        expert = i * EPISODE < n_expert
        for t, tr in enumerate(pool[i % len(pool)]):
            tr.expert = expert
            storage.add(tr, actor="e" if expert else "s", incarnation=0, episode=i, t=t)
    elapsed = time.perf_counter() - t0
    used = rss_bytes() - base
    frame = SPEC.heightmap_size**2 + int(np.prod(SPEC.in_hand_shape))
    naive = total * 2 * frame * 4
    sampled = []
    for _ in range(200):
        q0 = time.perf_counter()
        storage.sample(32, "selfplay", rng)
        sampled.append(time.perf_counter() - q0)
    out = {
        "transitions": total,
        "sizes": storage.sizes(),
        "frames": {t.name: t.frames_live for t in storage.tables},
        "rss_added_gb": used / 1e9,
        "naive_float32_no_sharing_gb": naive / 1e9,
        "ratio_naive_over_ours": naive / max(used, 1),
        "insert_us": elapsed / total * 1e6,
        "gather32_ms_p50": float(np.percentile(np.asarray(sampled) * 1e3, 50)),
    }
    print(
        f"RSS: {total} transitions add {out['rss_added_gb']:.2f} GB resident "
        f"(float32 obs+next without sharing: {out['naive_float32_no_sharing_gb']:.2f} GB, "
        f"{out['ratio_naive_over_ours']:.1f}x); insert {out['insert_us']:.0f} us; "
        f"gather(32) {out['gather32_ms_p50']:.2f} ms",
        flush=True,
    )
    return out


def wire_sizes() -> dict:
    tr = episode(np.random.default_rng(1))[0]
    meta = dict(actor="a", incarnation=0, episode=0, t=0, seq=0)
    f32 = len(encode_transition(tr, half=False, **meta))
    f16 = len(encode_transition(tr, **meta))
    z = len(encode_transition(tr, compress=True, **meta))
    t0 = time.perf_counter()
    for _ in range(200):
        encode_transition(tr, compress=True, **meta)
    enc_us = (time.perf_counter() - t0) / 200 * 1e6
    print(
        f"wire: float32 {f32} B, float16 {f16} B, float16+zstd {z} B ({f32 / z:.0f}x), encode+zstd {enc_us:.0f} us"
    )
    return {"float32_bytes": f32, "float16_bytes": f16, "zstd_bytes": z, "encode_zstd_us": enc_us}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--publishers", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    parser.add_argument("--rss-transitions", type=int, default=150_000)
    parser.add_argument("--out", default=str(OUT / "transport_replay.json"))
    args = parser.parse_args()
    info = print_machine()
    result = {"wire": wire_sizes()}
    result["ingest"] = bench_ingest(args.publishers, args.seconds)
    result["rss"] = bench_rss(args.rss_transitions)
    write_json(args.out, result, info)


if __name__ == "__main__":
    main()
