"""``asrse3 serve --checkpoint C``: a trained policy for a robot, over Zenoh (docs/inference.md).

    asrse3 serve --checkpoint runs/default/checkpoints/latest.ckpt --listen tcp/0.0.0.0:7448
    asrse3 serve --checkpoint C --demo --episodes 20        # the simulator plays the robot, through the client

No replay, no learner: the checkpoint's online networks answer ``serve/<name>/act`` (``common.act_wire``
``serve_request`` → ``serve_reply``). The reply holds the action as grid indices and as a pose in the
workspace frame (metres, radians): pixel centres for x and y; in x-y-θ the height is the simulator's
heuristic (the highest point in the 8×8 window around the pixel, minus the pick offset — at least 1 cm — or
plus the place offset; the wider window the simulator uses when placing a brick or roof needs the held
object's kind, which a request does not carry), in 6-DOF the grid's z, φ, ψ. Its Q-values and the
checkpoint's identity come with it. A malformed request gets an ``error`` reply; nothing it sends can stop
the server. The greedy chain runs as the local actor's (``learner.agent.QActing``, ``learner.precision``).

``--demo`` starts the server in this process and drives greedy episodes of the checkpoint's task through
``common.client.PolicyClient`` like a robot program would (it builds the in-hand image from its own
heightmap with ``common.client.in_hand_image``); episode k uses the env seed of ``asrse3 eval`` episode k,
so the printed success rate is the checkpoint's ``asrse3 eval`` rate for the same seed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import threading
import time
import zlib
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from actor.inference import BatchedPolicy
from common.act_wire import (
    ServeReply,
    decode_serve_request,
    encode_error,
    encode_serve_reply,
    request_id_of,
)
from common.actions import grid_from_config
from common.cli import add_config_args, command, load_args_config, setup_logging
from common.client import DEFAULT_NAME, DEFAULT_PORT, PolicyClient, in_hand_image
from common.config import Config, config_from_dict
from common.errors import UsageError
from common.geometry import heuristic_z
from common.keys import Keys, check_chunk
from common.loglimit import RefusalLog
from common.runtime import Stop, install_stop_signals
from common.transport import QueueQueryable, declare_alive, free_port, open_session
from common.wire import WireError, WireSpec
from learner.checkpoint import read_checkpoint

log = logging.getLogger(__name__)

POLL_SECONDS = 0.1


class PolicyServer:
    """A checkpoint's greedy policy answering serve requests; ``answer`` maps request bytes to reply bytes."""

    def __init__(self, checkpoint: str | Path, cfg: Config | None = None, device: str = "cpu") -> None:
        ckpt = read_checkpoint(checkpoint)
        self.cfg = cfg or config_from_dict(ckpt.config)
        self.spec = WireSpec.from_config(self.cfg)
        self.grid = grid_from_config(self.cfg.env)
        self.policy = BatchedPolicy(self.cfg, device)
        self.policy.chain.load_weights(ckpt.agent["nets"], arch=ckpt.arch)
        counters = ckpt.counters
        self.identity = {
            "file": Path(checkpoint).name,
            "arch": ckpt.arch,
            "step": int(counters.get("step", ckpt.agent.get("step", 0))),
            "version": int(counters.get("version", 0)),
            "crc32": zlib.crc32(Path(checkpoint).read_bytes()),  # of the whole file: which checkpoint exactly
            "task": self.cfg.env.task,
            "action_space": self.cfg.env.action_space,
        }
        env = self.cfg.env
        self.workspace = {
            "x": list(env.workspace_x),
            "y": list(env.workspace_y),
            "z": list(env.workspace_z),
            "heightmap_size": env.heightmap_size,
            "resolution": self.grid.resolution,
        }
        self.counters = {"requests": 0, "refused": 0}
        self.refusals = RefusalLog(log, "serve: refused requests")

    def reply_for(self, request: int, obs: Any) -> ServeReply:
        """The greedy action of one observation as grid indices, pose, primitive and Q-values."""
        result = self.policy.act(obs)
        action = result.actions[0]
        primitive = "place" if obs.holding else "pick"
        z = None
        if self.grid.action_space == "xyt":
            z = heuristic_z(obs.heightmap, int(action[0]), int(action[1]), primitive, self.cfg.env)
        pose = dataclasses.asdict(self.grid.to_pose(action, z))
        q_levels = [float(result.q_values[0][0].reshape(-1)[action[0] * self.grid.size + action[1]])]
        q_levels += [float(q[0][a]) for q, a in zip(result.q_values[1:], action[2:], strict=False)]
        return ServeReply(
            request=request,
            action=action,
            fields=self.grid.fields,
            pose=pose,
            primitive=primitive,
            q_value=q_levels[-1],
            q_levels=q_levels,
            checkpoint=self.identity,
            workspace=self.workspace,
        )

    def answer(self, data: bytes) -> bytes:
        """Reply bytes for request bytes: a serve reply, or an error reply naming what is wrong."""
        self.counters["requests"] += 1
        try:
            req = decode_serve_request(data, self.spec)
        except WireError as exc:
            self.counters["refused"] += 1
            self.refusals.warn("bad_request", "serve: refused a malformed request: %s", exc)
            return encode_error(request_id_of(data), "bad_request", str(exc))
        return encode_serve_reply(self.reply_for(req.request, req.obs))

    def run(
        self, stop: threading.Event, session: Any, name: str, ready: threading.Event | None = None
    ) -> None:
        """Serve ``serve/<name>/act`` of the config's run until ``stop``."""
        keys = Keys(self.cfg.run.name)
        queryable = QueueQueryable(session, keys.serve_act(name))
        token = declare_alive(session, keys, "serve", name)
        if ready is not None:
            ready.set()
        try:
            while not stop.is_set():
                query = queryable.get(timeout=POLL_SECONDS)
                if query is not None:
                    QueueQueryable.reply(query, self.answer(QueueQueryable.payload(query)))
        finally:
            token.undeclare()
            queryable.close()
            self.refusals.flush(force=True)


def demo_episode(client: PolicyClient, cfg: Config, env_seed: int) -> dict[str, Any]:
    """One greedy episode with the simulator as the robot: heightmap and gripper state out, pose back."""
    from actor.env.env import make

    env = make(cfg.env.task, cfg.env.action_space, seed=env_seed, config=cfg.env)
    latencies, info = [], {}
    try:
        obs, done, in_hand = env.reset(), False, None
        while not done:
            t0 = time.perf_counter()
            reply = client.act(obs.heightmap, obs.holding, in_hand)
            latencies.append((time.perf_counter() - t0) * 1e3)
            heightmap = obs.heightmap
            obs, _, done, info = env.step(reply.action)
            # the robot's own bookkeeping: what the hand holds comes from the heightmap the pick was chosen on
            in_hand = in_hand_image(heightmap, reply) if reply.primitive == "pick" and obs.holding else None
        steps = env.steps
    finally:
        env.close()
    success = bool(info.get("success"))
    reason = None if success else (info.get("invalid_reason") or "step cap")
    return {"success": success, "length": steps, "reason": reason, "latency_ms": latencies}


def run_demo(server: PolicyServer, name: str, episodes: int, seed: int) -> dict[str, Any]:
    """Serve in a thread of this process and play ``episodes`` through a ``PolicyClient``; the summary."""
    from actor.evaluate import eval_seed, wilson_interval
    from common.config import TransportConfig

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(TransportConfig(listen=[endpoint], shared_memory=False))
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=server.run, args=(stop, session, name, ready), daemon=True)
    thread.start()
    ready.wait(10)
    results = []
    try:
        with PolicyClient(endpoint, name, server.cfg.run.name) as client:
            for k in range(episodes):
                r = demo_episode(client, server.cfg, eval_seed(seed, k))
                results.append(r)
                outcome = "success" if r["success"] else f"failed ({r['reason']})"
                print(f"episode {k + 1}/{episodes}: {outcome} in {r['length']} steps", flush=True)
    finally:
        stop.set()
        thread.join(10)
        session.close()
    successes = sum(r["success"] for r in results)
    latencies = [ms for r in results for ms in r["latency_ms"]]
    return {
        "checkpoint": server.identity,
        "task": server.cfg.env.task,
        "episodes": episodes,
        "successes": successes,
        "success_rate": successes / max(episodes, 1),
        "ci95": list(wilson_interval(successes, episodes)),
        "mean_length": float(np.mean([r["length"] for r in results])) if results else 0.0,
        "failures": dict(Counter(r["reason"] for r in results if r["reason"] is not None)),
        "latency_ms_p50": float(np.percentile(latencies, 50)) if latencies else 0.0,
        "seed": seed,
    }


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        allow_abbrev=False,
        prog="asrse3 serve",
        description="serve a checkpoint's greedy policy to a robot (docs/inference.md)",
    )
    ap.add_argument("--checkpoint", required=True, help="learner checkpoint file")
    ap.add_argument("--name", default=DEFAULT_NAME, help=f"policy name in the key (default {DEFAULT_NAME})")
    ap.add_argument(
        "--listen",
        action="append",
        default=[],
        help=f"endpoint the robot connects to (default tcp/127.0.0.1:{DEFAULT_PORT}; tcp/0.0.0.0:PORT for others)",
    )
    ap.add_argument("--connect", action="append", default=[], help="Zenoh router endpoint to join instead")
    ap.add_argument("--device", default="cpu", choices=("auto", "cpu", "cuda"), help="default cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    ap.add_argument(
        "--demo", action="store_true", help="play the checkpoint's task in the simulator as the robot"
    )
    ap.add_argument("--episodes", type=int, default=10, help="--demo episodes (default 10)")
    ap.add_argument("--seed", type=int, default=0, help="--demo: episode k uses asrse3 eval's seed (seed, k)")
    add_config_args(ap)  # a config replacing the checkpoint's (same model and env)
    ap.add_argument("--json", action="store_true", help="--demo: print the summary as one JSON line")
    return ap


def _server(args: argparse.Namespace) -> PolicyServer:
    """The server of the checkpoint; a bad argument, config or checkpoint is one line (``UsageError``)."""
    try:
        check_chunk(args.name, "--name")
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        cfg = load_args_config(args) if args.config or args.set else None
        if args.threads > 0:
            import torch

            torch.set_num_threads(args.threads)
        return PolicyServer(args.checkpoint, cfg, args.device)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc


@command("asrse3 serve")
def serve_main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    setup_logging()
    server = _server(args)
    if args.demo:
        summary = run_demo(server, args.name, args.episodes, args.seed)
        lo, hi = summary["ci95"]
        print(
            f"{summary['task']}: success {summary['success_rate']:.3f} [95 % CI {lo:.3f}-{hi:.3f}] over "
            f"{summary['episodes']} episodes through the policy server (p50 request->reply "
            f"{summary['latency_ms_p50']:.1f} ms)",
            flush=True,
        )
        if args.json:
            print(json.dumps(summary), flush=True)
        return 0
    return _serve_forever(server, args)


def _serve_forever(server: PolicyServer, args: argparse.Namespace) -> int:
    from common.config import TransportConfig

    listen = args.listen or ([] if args.connect else [f"tcp/127.0.0.1:{DEFAULT_PORT}"])
    mode = "client" if args.connect and not args.listen else "peer"
    session = open_session(
        TransportConfig(mode=mode, listen=listen, connect=args.connect, shared_memory=False)
    )
    stop = install_stop_signals(Stop())
    key = Keys(server.cfg.run.name).serve_act(args.name)
    ident = server.identity
    log.info(
        "serving %s (%s step %d, %s) on %s via %s",
        ident["file"],
        ident["action_space"],
        ident["step"],
        ident["arch"],
        key,
        ", ".join(listen + args.connect),
    )
    try:
        server.run(stop, session, args.name)
    finally:
        session.close()
    log.info("serve: %d requests, %d refused", server.counters["requests"], server.counters["refused"])
    return 0
