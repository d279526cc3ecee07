"""Actor step time with and without Rerun logging, and the actor's env steps/s with the learned policy.

    python bench/viz_overhead.py [--task 2s] [--steps 200] [--size compact] [--width 1.0] [--every 1 5]

Runs the actor loop in one process on one torch thread (``ActorPolicy.act`` → ``env.step`` →
``Viz.log_actor_step`` on the chosen steps), random-init weights, ε = 0, fresh episodes as they end; first
without logging (the baseline), then logging every N-th step to an .rrd file. Per mode: env steps/s, mean
and p50/p99 step time, its split into act / env / log, and the overhead against the baseline measured in
the same run. Writes bench/out/viz_overhead.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from report import print_machine, write_json

from common.config import Config


def run_mode(cfg: Config, steps: int, every: int, rrd: Path | None, seed: int) -> dict:
    from actor.env.env import make
    from actor.policy import ActorPolicy
    from common.viz import Viz

    viz_cfg = dataclasses.replace(
        cfg.viz, enabled=rrd is not None, save=str(rrd or ""), every=every, actors=1
    )
    viz = Viz(viz_cfg, cfg.run.name, "actor", 0)
    torch.manual_seed(seed)  # the same weights, hence the same episodes, in every mode
    policy = ActorPolicy(cfg)
    policy.load_state(policy.chain.weights(), version=1)
    env = make(cfg.env.task, cfg.env.action_space, seed=seed, config=cfg.env)
    times = np.zeros((steps, 3))
    obs, done, episodes = env.reset(), False, 0
    start = time.perf_counter()
    for k in range(steps):
        t0 = time.perf_counter()
        result = policy.act(obs)
        action = result.actions[0]
        t1 = time.perf_counter()
        next_obs, _, done, _ = env.step(action)
        t2 = time.perf_counter()
        if viz.wants_frame(k):
            levels = {f"q{i + 2}": q[0] for i, q in enumerate(result.q_values[1:])}
            pixel = (int(action[0]), int(action[1]))
            viz.log_actor_step(k, obs.heightmap, obs.in_hand, result.q_values[0][0], pixel, levels)
        t3 = time.perf_counter()
        times[k] = (t1 - t0, t2 - t1, t3 - t2)
        obs = next_obs
        if done:
            obs, episodes = env.reset(), episodes + 1
    wall = time.perf_counter() - start
    viz.close()
    env.close()
    total = times.sum(axis=1) * 1e3
    return {
        "mode": "off" if rrd is None else f"every {every}",
        "steps": steps,
        "episodes": episodes,
        "steps_per_s": steps / wall,
        "step_ms_mean": float(total.mean()),
        "step_ms_p50": float(np.percentile(total, 50)),
        "step_ms_p99": float(np.percentile(total, 99)),
        "act_ms": float(times[:, 0].mean() * 1e3),
        "env_ms": float(times[:, 1].mean() * 1e3),
        "log_ms": float(times[:, 2].mean() * 1e3),
        "rrd_mb": rrd.with_name(f"{rrd.stem}.actor-0{rrd.suffix}").stat().st_size / 1e6 if rrd else 0.0,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="2s")
    ap.add_argument("--action-space", choices=("xyt", "6dof"), default="xyt")
    ap.add_argument("--size", choices=("compact", "paper"), default="compact")
    ap.add_argument("--width", type=float, default=1.0)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--every", type=int, nargs="+", default=[1, 5])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    from common.config import load_config

    cfg = load_config(
        None,
        [
            f"env.task={args.task}",
            f"env.action_space={args.action_space}",
            f"model.size={args.size}",
            f"model.width={args.width}",
            "learner.device=cpu",
            "run.name=bench-viz",
        ],
    )
    info = print_machine()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        modes = [(1, None)] + [(n, Path(tmp) / f"every{n}.rrd") for n in args.every]
        for every, rrd in modes:
            rows.append(run_mode(cfg, args.steps, every, rrd, args.seed))
            r = rows[-1]
            r["overhead"] = r["step_ms_mean"] / rows[0]["step_ms_mean"] - 1.0
            print(
                f"{r['mode']:>9}: {r['steps_per_s']:6.1f} steps/s  step {r['step_ms_mean']:6.1f} ms "
                f"(p50 {r['step_ms_p50']:.1f}, p99 {r['step_ms_p99']:.1f})  act {r['act_ms']:.1f}  "
                f"env {r['env_ms']:.1f}  log {r['log_ms']:.2f} ms  overhead {100 * r['overhead']:+.1f} %  "
                f"rrd {r['rrd_mb']:.1f} MB",
                flush=True,
            )
    setting = {"task": args.task, "model": f"{args.size} width {args.width}"}
    write_json("viz_overhead.json", {"setting": setting, "rows": rows}, info)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
