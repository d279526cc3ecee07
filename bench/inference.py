"""Central inference against local inference, and the policy server's latency, over real Zenoh on one host.

    python bench/inference.py [--size paper] [--width 1] [--actors 4] [--seconds 30] [--serve-requests 200]

1. Actors: ``--actors`` processes step the real 2s env with a greedy policy of random weights (episodes run
   to their step cap) for ``--seconds`` each, first with local inference (``actor.policy.LearnedPolicy``, one
   torch thread each, as ``asrse3 actor`` runs), then with remote inference (``actor.remote.RemotePolicy``
   asking one ``asrse3 inference`` process). Reports env steps/s of all actors together for both, the
   remote/local ratio, the server's batching factor (requests per forward pass) and the actors' request →
   reply latency p50/p99.
2. Policy server: ``asrse3 serve`` on a compact width-0.25 checkpoint in its own process; this process asks
   it ``--serve-requests`` times through ``common.client.PolicyClient`` (real 2s heightmaps) and reports
   p50/p99 request → reply (goal ≤ 20 ms on CPU).

Writes bench/out/inference.json. On a shared CPU the absolute numbers move with the load; the ratios of
one run are the result.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from report import print_machine, write_json

from common.config import TransportConfig, load_config
from common.ops.supervisor import free_port

ROOT = Path(__file__).resolve().parents[1]
RUN = "bench-inference"


def _sets(args: argparse.Namespace, port: int) -> list[str]:
    return [
        f"run.name={RUN}",
        f"model.size={args.size}",
        f"model.width={args.width}",
        f"env.action_space={args.action_space}",
        "env.task=2s",
        "learner.device=cpu",
        "transport.shared_memory=false",
        f"transport.connect=[tcp/127.0.0.1:{port}]",
        f"inference.max_batch={args.max_batch}",
        f"inference.max_wait_ms={args.max_wait_ms}",
        "inference.timeout_s=30",
    ]


def _actor(sets: list[str], mode: str, weights: bytes, ident: int, seconds: float, out: mp.Queue) -> None:
    """One actor process: env steps for ``seconds`` with local or remote inference."""
    import torch

    from actor.env.env import make
    from common.transport import open_session

    torch.set_num_threads(1)
    cfg = load_config(None, sets)
    env = make("2s", cfg.env.action_space, seed=ident, config=cfg.env)
    session = remote = None
    if mode == "local":
        from actor.policy import LearnedPolicy

        policy = LearnedPolicy(cfg)
        policy.apply(weights)
        choose = lambda obs: policy.act(obs).actions[0]  # noqa: E731
    else:
        from actor.remote import RemotePolicy

        session = open_session(cfg.transport)
        remote = RemotePolicy(session, cfg, f"bench{ident}", start_timeout=120)
        choose = lambda obs: remote.act(obs).action  # noqa: E731
        choose(env.reset())  # waits for the server and its weights
    latencies, steps, obs = [], 0, env.reset()
    start = time.monotonic()
    while time.monotonic() - start < seconds:
        t0 = time.perf_counter()
        action = choose(obs)
        latencies.append((time.perf_counter() - t0) * 1e3)
        obs, _, done, _ = env.step(action)
        steps += 1
        if done:
            obs = env.reset()
    out.put({"steps": steps, "seconds": time.monotonic() - start, "latency_ms": latencies})
    if remote is not None:
        remote.close()
        session.close()
    env.close()


def _run_actors(args: argparse.Namespace, sets: list[str], mode: str, weights: bytes) -> dict:
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    procs = [
        ctx.Process(target=_actor, args=(sets, mode, weights, i, args.seconds, out))
        for i in range(args.actors)
    ]
    for p in procs:
        p.start()
    results = [out.get(timeout=args.seconds + 600) for _ in procs]
    for p in procs:
        p.join(60)
    lat = [ms for r in results for ms in r["latency_ms"]]
    return {
        "mode": mode,
        "actors": args.actors,
        "steps_per_s": sum(r["steps"] / r["seconds"] for r in results),
        "steps": sum(r["steps"] for r in results),
        "act_ms_p50": float(np.percentile(lat, 50)),
        "act_ms_p99": float(np.percentile(lat, 99)),
    }


def _weights(cfg) -> bytes:  # noqa: ANN001
    import torch

    from common.wire import encode_weights
    from learner.agent import QActing

    torch.manual_seed(0)
    policy = QActing(cfg, device="cpu")
    return encode_weights(1, 0, policy.arch, policy.weights())


def bench_actors(args: argparse.Namespace) -> dict:
    """Local vs remote inference, the same actors and env, one after the other."""
    from common.transport import open_session

    port = free_port()
    sets = _sets(args, port)
    weights = _weights(load_config(None, sets))
    hub = open_session(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    answer = hub.declare_queryable(
        f"asrse3/{RUN}/weights/latest", lambda q: (q.reply(q.key_expr, weights), q.drop())
    )
    try:
        local = _run_actors(args, sets, "local", weights)
        print(f"local : {local}", flush=True)
        cmd = [sys.executable, "-m", "common.cli", "inference", "--id", "0", "--device", "cpu", "--json"]
        cmd += [a for s in sets for a in ("--set", s)] + ["--threads", str(args.server_threads)]
        server = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
        remote = _run_actors(args, sets, "remote", weights)
        server.send_signal(signal.SIGTERM)
        stats = json.loads(server.communicate(timeout=60)[0].strip().splitlines()[-1])
        remote |= {
            k: stats[k]
            for k in ("batching_factor", "batches", "requests", "service_ms_p50", "service_ms_p99")
        }
        print(f"remote: {remote}", flush=True)
    finally:
        answer.undeclare()
        hub.close()
    return {
        "local": local,
        "remote": remote,
        "remote_over_local": remote["steps_per_s"] / local["steps_per_s"],
    }


def bench_serve(requests: int, threads: int) -> dict:
    """p50/p99 request → reply of ``asrse3 serve`` (compact, width 0.25, CPU) from this process."""
    import torch

    from actor.env.env import make
    from common.client import PolicyClient
    from learner.agent import Agent
    from learner.checkpoint import save_checkpoint

    cfg = load_config(None, ["model.width=0.25", "learner.device=cpu", "env.task=2s"])
    torch.manual_seed(0)
    folder = Path(tempfile.mkdtemp(prefix="bench-serve-"))
    ckpt = save_checkpoint(folder / "compact.ckpt", cfg, Agent(cfg).state_dict(), {"step": 0})
    port = free_port()
    cmd = [sys.executable, "-m", "common.cli", "serve", "--checkpoint", str(ckpt), "--threads", str(threads)]
    server = subprocess.Popen(cmd + ["--listen", f"tcp/127.0.0.1:{port}"], cwd=ROOT)
    env = make("2s", "xyt", seed=0)
    maps = [env.reset().heightmap for _ in range(8)]
    env.close()
    try:
        with PolicyClient(f"tcp/127.0.0.1:{port}", timeout=120) as client:
            client.act(maps[0])  # the server is up
            lat = []
            for i in range(requests):
                t0 = time.perf_counter()
                client.act(maps[i % len(maps)])
                lat.append((time.perf_counter() - t0) * 1e3)
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(60)
    return {
        "requests": requests,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="paper", choices=("paper", "compact"))
    ap.add_argument("--width", type=float, default=1.0)
    ap.add_argument("--action-space", default="xyt", choices=("xyt", "6dof"))
    ap.add_argument("--actors", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--max-batch", type=int, default=16)
    ap.add_argument("--max-wait-ms", type=float, default=5.0)
    # one torch thread: on a CPU the actors share, more threads wait on each other (measured 20x slower here)
    ap.add_argument("--server-threads", type=int, default=1, help="torch threads of the servers (default 1)")
    ap.add_argument("--serve-requests", type=int, default=200)
    ap.add_argument("--skip-actors", action="store_true")
    args = ap.parse_args()
    info = print_machine()
    result: dict = {"args": vars(args)}
    if not args.skip_actors:
        result["actors"] = bench_actors(args)
    result["serve"] = bench_serve(args.serve_requests, args.server_threads)
    print(json.dumps(result, indent=1))
    if "actors" in result:
        a = result["actors"]
        print(
            f"\n{args.size} w{args.width} {args.action_space}, {args.actors} actors: local "
            f"{a['local']['steps_per_s']:.2f} env steps/s, remote {a['remote']['steps_per_s']:.2f} "
            f"({a['remote_over_local']:.2f}x); batching factor {a['remote']['batching_factor']:.2f}; "
            f"remote act p50/p99 {a['remote']['act_ms_p50']:.0f}/{a['remote']['act_ms_p99']:.0f} ms"
        )
    s = result["serve"]
    print(f"policy server (compact w0.25, CPU): p50 {s['p50_ms']:.1f} ms, p99 {s['p99_ms']:.1f} ms")
    write_json("inference.json", result, info)


if __name__ == "__main__":
    main()
