"""Secure-profile overhead: ingest rate and weight-broadcast latency, open vs secure profile, in one run.

    python bench/secure_overhead.py [--seconds 8] [--publishers 2] [--repeats 20] [--rounds 2] [--profiles ...]

Both profiles use the same topology on loopback: a Zenoh router process, ``asrse3 replay`` as its client,
``--publishers`` synthetic actor processes (``TransitionSender``, 5-step episodes as fast as acks allow) and
this process as the learner, publishing compact-model weight messages that a subscriber process takes
(CLOCK_MONOTONIC is system-wide, so publish → taken compares across processes). The open profile is plain
TCP without authentication; the secure one is what ``asrse3 certs`` sets up: TLS only, mutual TLS,
user/password per role and the default-deny ACL at the router. Shared memory is off in both (a secure
deployment turns it off; across hosts it does not apply). Profiles alternate for ``--rounds`` rounds so that
load from other processes on the machine hits both alike. ``--profiles open secure tls-no-acl`` adds a
diagnostic profile (TLS and authentication, no access-control policy) that splits the overhead. Reports transitions/s ingested (durable, acked)
and p50 / p95 publish → taken latency of weights, and writes bench/out/secure_overhead.json.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from report import print_machine, write_json

from common.config import SecurityConfig, TransportConfig, load_config
from common.keys import Keys
from common.ops.supervisor import free_port

RUN = "bench-secure"
EPISODE = 5


def _transport(profile: dict, user: str) -> TransportConfig:
    sec = SecurityConfig(enabled=profile["secure"], dir=profile["dir"], user=user)
    return TransportConfig(mode="client", connect=[profile["endpoint"]], shared_memory=False, security=sec)


def _episode(rng: np.random.Generator) -> list:
    from common.transition import Observation, Transition
    from common.wire import WireSpec

    spec = WireSpec.from_config(load_config(None))
    frames = []
    for _ in range(EPISODE + 1):
        hm = np.zeros(spec.heightmap_shape, np.float32)
        x, y = rng.integers(5, 80, 2)
        hm[x : x + 10, y : y + 10] = rng.uniform(0.02, 0.12)
        frames.append(Observation(hm, rng.uniform(0, 0.05, spec.in_hand_shape).astype(np.float32), False))
    act = [np.array([t, t, t % 8]) for t in range(EPISODE)]
    return [
        Transition(frames[t], act[t], 0.0, t == EPISODE - 1, frames[t + 1], EPISODE - t, False)
        for t in range(EPISODE)
    ]


def _publisher(profile: dict, ident: int, go, stop, out) -> None:  # noqa: ANN001 - mp events and queue
    from actor.outbox import TransitionSender
    from common.transport import open_session

    session = open_session(_transport(profile, f"actor-{ident}"))
    sender = TransitionSender(session, Keys(RUN), str(ident), int(time.time() * 1000), outbox_size=1024)
    eps = [_episode(np.random.default_rng(ident * 100 + i)) for i in range(4)]
    out.put("ready")
    go.wait()
    e = 0
    while not stop.is_set():
        for t, tr in enumerate(eps[e % len(eps)]):
            sender.send(tr, episode=e, t=t)
        e += 1
    sender.flush(timeout=30.0)
    out.put("done")
    sender.close()
    session.close()


def _weights_taker(profile: dict, repeats: int, ready, out) -> None:  # noqa: ANN001
    from common.transport import QueueSubscriber, open_session

    session = open_session(_transport(profile, "actor-0"))
    sub = QueueSubscriber(session, Keys(RUN).weights)
    ready.set()
    taken = []
    deadline = time.monotonic() + 60 + repeats * 2
    while len(taken) < repeats and time.monotonic() < deadline:
        item = sub.get(timeout=1.0)
        if item is not None:
            taken.append(time.monotonic())
    out.put(taken)
    session.close()


def _start(cmd: list[str], log: Path) -> subprocess.Popen:
    with open(log, "wb") as f:
        return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT)


def _profiles(tmp: Path, publishers: int) -> dict[str, dict]:
    open_port, tls_port, noacl_port = free_port(), free_port(), free_port()
    secrets = tmp / "secrets"
    cmd = [sys.executable, "-m", "common.cli", "certs", "--out", str(secrets), "--actors", str(publishers)]
    subprocess.run(
        [*cmd, "--run", RUN, "--listen", f"tls/127.0.0.1:{tls_port}"], check=True, capture_output=True
    )
    conf = json.loads((secrets / "router.json5").read_text().split("\n", 1)[1])
    conf["access_control"]["enabled"] = False
    conf["listen"]["endpoints"] = [f"tls/127.0.0.1:{noacl_port}"]
    (secrets / "router-noacl.json5").write_text(json.dumps(conf))
    return {
        "open": {
            "secure": False,
            "dir": "",
            "endpoint": f"tcp/127.0.0.1:{open_port}",
            "router": ["router", "--listen", f"tcp/127.0.0.1:{open_port}", "--no-shm"],
        },
        "secure": {
            "secure": True,
            "dir": str(secrets),
            "endpoint": f"tls/localhost:{tls_port}",
            "router": ["router", "--zenoh-config", str(secrets / "router.json5")],
        },
        # diagnostic: TLS and authentication without the access-control policy, to split the overhead
        "tls-no-acl": {
            "secure": True,
            "dir": str(secrets),
            "endpoint": f"tls/localhost:{noacl_port}",
            "router": ["router", "--zenoh-config", str(secrets / "router-noacl.json5")],
        },
    }


def _replay_cmd(tmp: Path, name: str, profile: dict) -> list[str]:
    t = {"mode": "client", "connect": [profile["endpoint"]], "shared_memory": False}
    t["security"] = {"enabled": profile["secure"], "dir": profile["dir"], "user": "replay"}
    cfg = {
        "run": {"name": RUN},
        "transport": t,
        "replay": {"storage_dir": str(tmp / name / "replay"), "min_size": 32, "samples_per_insert": 1e6},
    }
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return [sys.executable, "-m", "common.cli", "replay", "--config", str(path)]


def _inserted(session, timeout: float = 30.0) -> int:  # noqa: ANN001
    from common.transport import QueueSubscriber
    from common.wire import decode_stats

    sub = QueueSubscriber(session, Keys(RUN).stats("replay", 0))
    try:
        item = sub.get(timeout=timeout)
        if item is None:
            raise RuntimeError("no stats from the replay (see its log in the temporary folder)")
        return int(decode_stats(item[1]).data["inserted"]["selfplay"])
    finally:
        sub.close()


def _ingest(profile: dict, session, publishers: int, seconds: float) -> float:  # noqa: ANN001
    ctx = mp.get_context("spawn")
    out, go, stop = ctx.Queue(), ctx.Event(), ctx.Event()
    procs = [ctx.Process(target=_publisher, args=(profile, i, go, stop, out)) for i in range(publishers)]
    for p in procs:
        p.start()
    for _ in procs:
        out.get(timeout=300)
    go.set()
    time.sleep(1.0)  # past the start-up transient
    before, t0 = _inserted(session), time.monotonic()
    time.sleep(seconds)
    after, dt = _inserted(session), time.monotonic() - t0
    stop.set()
    for _ in procs:
        out.get(timeout=120)
    for p in procs:
        p.join(timeout=30)
    return (after - before) / dt


def _broadcast(profile: dict, session, repeats: int) -> list[float]:  # noqa: ANN001
    from common.transport import DataPublisher
    from common.wire import encode_weights
    from learner.agent import QActing

    cfg = load_config(None, ["learner.device=cpu", f"run.name={RUN}"])
    policy = QActing(cfg, device="cpu")
    data = [encode_weights(v, v, policy.arch, policy.weights()) for v in range(1, repeats + 1)]
    print(f"weights message: {len(data[0]) / 1e6:.2f} MB", flush=True)
    ctx = mp.get_context("spawn")
    ready, out = ctx.Event(), ctx.Queue()
    proc = ctx.Process(target=_weights_taker, args=(profile, repeats, ready, out))
    proc.start()
    ready.wait(120)
    pub = DataPublisher(session, Keys(RUN).weights)
    pub.wait_matched(30)
    sent = []
    for msg in data:
        sent.append(time.monotonic())
        pub.put(msg)
        time.sleep(0.2)
    taken = out.get(timeout=120)
    proc.join(30)
    pub.close()
    return [(t - s) * 1e3 for s, t in zip(sent, taken, strict=False)]


def measure(tmp: Path, name: str, profile: dict, args: argparse.Namespace) -> dict:
    """One round of one profile: router + replay up, ingest for ``args.seconds``, then weight broadcasts."""
    from common.transport import open_session

    procs = [_start([sys.executable, "-m", "common.cli", *profile["router"]], tmp / f"{name}-router.log")]
    time.sleep(1.5)
    procs.append(_start(_replay_cmd(tmp, name, profile), tmp / f"{name}-replay.log"))
    operator = open_session(_transport(profile, "operator"))  # reads the replay's stats
    learner = open_session(_transport(profile, "learner"))  # publishes weights
    try:
        _inserted(operator, timeout=60)
        rate = _ingest(profile, operator, args.publishers, args.seconds)
        lat = np.asarray(_broadcast(profile, learner, args.repeats))
    finally:
        learner.close()
        operator.close()
        for p in reversed(procs):
            p.terminate()
            p.wait(timeout=30)
    return {
        "profile": name,
        "ingested_per_s": rate,
        "weights_received": int(lat.size),
        "weights_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
        "weights_ms_p95": float(np.percentile(lat, 95)) if lat.size else None,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="ingest measurement per round")
    ap.add_argument("--publishers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=20, help="weight messages per round")
    ap.add_argument("--rounds", type=int, default=2, help="alternations of the profiles")
    ap.add_argument(
        "--profiles", nargs="+", default=["open", "secure"], choices=("open", "secure", "tls-no-acl")
    )
    args = ap.parse_args(argv)
    info = print_machine()
    tmp = Path(tempfile.mkdtemp(prefix="asrse3-secure-bench-"))
    profiles = {k: v for k, v in _profiles(tmp, args.publishers).items() if k in args.profiles}
    rows = []
    for r in range(args.rounds):
        for name, profile in profiles.items():
            rows.append(measure(tmp, f"{name}{r}", profile, args) | {"round": r})
            x = rows[-1]
            print(
                f"round {r} {name:>6}: {x['ingested_per_s']:7.0f} transitions/s ingested, weights publish→taken "
                f"p50 {x['weights_ms_p50'] or float('nan'):6.2f} ms p95 {x['weights_ms_p95'] or float('nan'):6.2f} ms "
                f"({x['weights_received']}/{args.repeats})",
                flush=True,
            )
    summary = {}
    for name in profiles:
        mine = [x for x in rows if x["profile"][: -len(str(x["round"]))] == name]
        summary[name] = {
            "ingested_per_s": float(np.mean([x["ingested_per_s"] for x in mine])),
            "weights_ms_p50": float(np.mean([x["weights_ms_p50"] for x in mine if x["weights_ms_p50"]])),
        }
    for name in [n for n in summary if n != "open" and "open" in summary]:
        ingest = summary[name]["ingested_per_s"] / summary["open"]["ingested_per_s"] - 1
        latency = summary[name]["weights_ms_p50"] / summary["open"]["weights_ms_p50"] - 1
        print(
            f"{name} vs open: ingest {ingest * 100:+.1f} %, weights p50 latency {latency * 100:+.1f} % (goal: 15 %)"
        )
    write_json("secure_overhead.json", {"rows": rows, "summary": summary, "args": vars(args)}, info)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
