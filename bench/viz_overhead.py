"""What metrics and Rerun logging cost the actor and the learner, against logging off, measured in one run.

    python bench/viz_overhead.py [--task 2s] [--steps 200] [--width 0.25] [--every 10] [--learner-steps 20]

Actor: the actor loop in one process on one torch thread (``LearnedPolicy.act`` → ``env.step``, random-init
weights, ε = 0, fresh episodes as they end), first with logging off, then with the Rerun logging of
``common.viz`` at ``viz.every`` = N (all steps of every N-th episode, each episode's outcome) and the metrics
recorder fed each episode's stats (in a real run it lives in the supervisor, so this overstates the actor's
share). Per mode: env steps/s, mean / p50 / p99 step time, its split into act / env / log, the overhead.

Learner: ``Agent.update`` on random batches, with the learner's per-step ``Viz.log_curves`` of its loss
terms and one metrics-recorder message per step (the real cadence is one a second), against none.

Every mode runs with the same seed (same weights, same episodes), alternating off/on ``--repeats`` times
so that load on a shared machine hits both alike. Two measures: the paired step-time ratio (noisy when other
work shares the cores) and the time inside the logging calls as a share of the rest of the step (what logging
takes from the loop, insensitive to that noise). Writes bench/out/viz_overhead.json.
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
from common.rundir import RunDir


def actor_mode(cfg: Config, steps: int, every: int, out: Path | None, seed: int) -> dict:
    from actor.env.env import make
    from actor.policy import LearnedPolicy
    from common.actions import grid_from_config
    from common.ops.metrics import MetricsRecorder
    from common.viz import Viz

    on = out is not None
    viz_cfg = dataclasses.replace(cfg.viz, enabled=on, save=str(out / "run.rrd") if on else "", every=every)
    viz = Viz(viz_cfg, cfg.run.name, "actor", 0, grid=grid_from_config(cfg.env))
    recorder = MetricsRecorder(RunDir(out).metrics) if on else None
    torch.manual_seed(seed)  # the same weights, hence the same episodes, in every mode
    policy = LearnedPolicy(cfg)
    policy.load_state(policy.chain.weights(), version=1)
    env = make(cfg.env.task, cfg.env.action_space, seed=seed, config=cfg.env)
    times = np.zeros((steps, 3))
    obs, episode, length, recorder_s = env.reset(), 0, 0, 0.0
    start = time.perf_counter()
    for k in range(steps):
        t0 = time.perf_counter()
        result = policy.act(obs)
        action = result.actions[0]
        t1 = time.perf_counter()
        next_obs, reward, done, info = env.step(action)
        t2 = time.perf_counter()
        length += 1
        if viz.wants_episode(episode):
            viz.log_step(obs.heightmap, obs.in_hand, [q[0] for q in result.q_values], action)
        if done and on:
            viz.log_episode(bool(info.get("success")), length)
            t3 = time.perf_counter()
            stats = {"success": bool(info.get("success")), "length": length, "reward": float(reward),
                     "policy_version": 1, "episode": episode, "steps_per_s": 10.0}  # fmt: skip
            recorder.on_stats("actor", "0", time.time(), stats)
            recorder_s += time.perf_counter() - t3
        times[k] = (t1 - t0, t2 - t1, time.perf_counter() - t2)
        obs = next_obs
        if done:
            obs, episode, length = env.reset(), episode + 1, 0
    wall = time.perf_counter() - start
    viz.close()
    if recorder is not None:
        recorder.close()
    env.close()
    total = times.sum(axis=1) * 1e3
    return {
        "role": "actor",
        "mode": f"viz.every {every} + metrics" if on else "off",
        "steps": steps,
        "episodes": episode,
        "steps_per_s": steps / wall,
        "step_ms_mean": float(total.mean()),
        "step_ms_p50": float(np.percentile(total, 50)),
        "step_ms_p99": float(np.percentile(total, 99)),
        "act_ms": float(times[:, 0].mean() * 1e3),
        "env_ms": float(times[:, 1].mean() * 1e3),
        "log_ms": float(times[:, 2].mean() * 1e3),
        "recorder_ms": recorder_s / steps * 1e3,  # of log_ms: the metrics recorder (a supervisor's cost)
    }


def learner_mode(cfg: Config, steps: int, out: Path | None, seed: int) -> dict:
    from train_step import synthetic_batch

    from common.actions import grid_from_config
    from common.ops.metrics import MetricsRecorder
    from common.viz import Viz
    from learner.agent import Agent

    on = out is not None
    viz_cfg = dataclasses.replace(cfg.viz, enabled=on, save=str(out / "run.rrd") if on else "")
    viz = Viz(viz_cfg, cfg.run.name, "learner", 0, grid=grid_from_config(cfg.env))
    recorder = MetricsRecorder(RunDir(out).metrics) if on else None
    torch.manual_seed(seed)
    agent = Agent(cfg)
    rng = np.random.default_rng(seed)
    batches = [synthetic_batch(cfg, cfg.learner.batch_size, rng) for _ in range(4)]
    agent.update(batches[0])  # warm-up (allocations, first-call compilation)
    step_ms, log_ms = [], []
    for k in range(steps):
        t0 = time.perf_counter()
        m = agent.update(batches[k % len(batches)])
        t1 = time.perf_counter()
        if on:
            curves = {
                f"learner/loss/{n.removeprefix('loss_')}": v for n, v in m.items() if n.startswith("loss_")
            }
            curves |= {"learner/loss/total": m["loss"], "learner/td_error": m.get("td_error", 0.0)}
            viz.log_curves(curves, agent.step)
            recorder.on_stats("learner", "0", time.time(), m | {"steps_per_s": 1.0})
        t2 = time.perf_counter()
        step_ms.append((t1 - t0) * 1e3)
        log_ms.append((t2 - t1) * 1e3)
    viz.close()
    if recorder is not None:
        recorder.close()
    total = np.add(step_ms, log_ms)
    return {
        "role": "learner",
        "mode": "curves + metrics every step" if on else "off",
        "steps": steps,
        "steps_per_s": 1e3 / float(total.mean()),
        "step_ms_mean": float(total.mean()),
        "update_ms": float(np.mean(step_ms)),
        "log_ms": float(np.mean(log_ms)),
    }


def _print(r: dict, base: dict) -> None:
    r["overhead"] = r["step_ms_mean"] / base["step_ms_mean"] - 1.0
    print(
        f"{r['role']:>7} {r['mode']:>28}: {r['steps_per_s']:7.2f} steps/s  step {r['step_ms_mean']:7.1f} ms  "
        f"log {r['log_ms']:.2f} ms (recorder {r.get('recorder_ms', 0.0):.2f})  overhead {100 * r['overhead']:+.1f} %",
        flush=True,
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="2s")
    ap.add_argument("--action-space", choices=("xyt", "6dof"), default="xyt")
    ap.add_argument("--size", choices=("compact", "paper"), default="compact")
    ap.add_argument("--width", type=float, default=0.25)
    ap.add_argument("--steps", type=int, default=200, help="actor steps per mode")
    ap.add_argument("--every", type=int, default=10, help="viz.every: log every N-th episode")
    ap.add_argument("--learner-steps", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=2, help="off/on pairs per role")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    from common.config import load_config

    cfg = load_config(None, [f"env.task={args.task}", f"env.action_space={args.action_space}",
                             f"model.size={args.size}", f"model.width={args.width}", "learner.device=cpu",
                             "run.name=bench-viz", "viz.actors=1"])  # fmt: skip
    torch.set_num_threads(1)
    info = print_machine()
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            base = actor_mode(cfg, args.steps, args.every, None, args.seed)
            on = actor_mode(cfg, args.steps, args.every, Path(tmp) / f"actor{i}", args.seed)
            _print(base, base), _print(on, base)
            rows += [base, on]
        for i in range(args.repeats):
            base = learner_mode(cfg, args.learner_steps, None, args.seed)
            on = learner_mode(cfg, args.learner_steps, Path(tmp) / f"learner{i}", args.seed)
            _print(base, base), _print(on, base)
            rows += [base, on]
    summary = {}
    for role in ("actor", "learner"):
        off = [r for r in rows if r["role"] == role and r["mode"] == "off"]
        on = [r for r in rows if r["role"] == role and r["mode"] != "off"]
        paired = sum(r["step_ms_mean"] for r in on) / sum(r["step_ms_mean"] for r in off) - 1.0
        share = sum(r["log_ms"] for r in on) / sum(r["step_ms_mean"] - r["log_ms"] for r in on)
        viz_only = sum(r["log_ms"] - r.get("recorder_ms", 0.0) for r in on) / sum(
            r["step_ms_mean"] - r["log_ms"] for r in on
        )
        summary[role] = {"paired": paired, "log_share": share, "viz_share": viz_only}
        print(
            f"{role}: step time {100 * paired:+.1f} % with logging (off/on pairs); time in the logging calls "
            f"{100 * share:.2f} % of the rest of the step ({100 * viz_only:.2f} % without the metrics recorder)",
            flush=True,
        )
    setting = {"task": args.task, "model": f"{args.size} width {args.width}", "viz.every": args.every}
    write_json("viz_overhead.json", {"setting": setting, "overhead": summary, "rows": rows}, info)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
