"""Env throughput with the deconstruction expert, one process: steps/s, validity, sim steps, wall split.

    python bench/env_throughput.py --tasks 4s h4 --episodes 20 [--action-space xyt] [--seed 0]
        [--env approach_steps=20 lift_steps=12]   # EnvConfig overrides, to compare settings

Per task: env steps per second of wall time (episode setup included: a fresh env and its goal structure
per episode, as the generator does), the same over step time only, the valid-episode rate, mean
simulation steps per PICK and per PLACE, and the share of step time spent in physics, rendering and Python
(from ``info["timing"]``). Prints a table and writes bench/out/env_throughput_<action space>.json.
Goals (project issue #2): ≥ 60 steps/s on 4s and h4; validity ≥ 98 % on block tasks, ≥ 90 % random/ramp.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections import Counter
from pathlib import Path

import numpy as np
from report import OUT, print_machine, write_json

from actor.expert_gen import run_episode
from common.config import EnvConfig, ExpertConfig

DEFAULT_TASKS = ("2s", "4s", "4h1", "5h1", "h2", "h3", "h4", "imdis", "imran", "imh2", "imh3")


def parse_overrides(items: list[str]) -> dict:
    """``KEY=VALUE`` pairs as EnvConfig overrides, each VALUE parsed as the field's current type."""
    defaults = EnvConfig()
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not hasattr(defaults, key):
            raise ValueError(f"--env: expected FIELD=VALUE with an EnvConfig field, got {item!r}")
        out[key] = type(getattr(defaults, key))(value)
    return out


def bench_task(task: str, action_space: str, episodes: int, seed: int, overrides: dict | None = None) -> dict:
    env_cfg = dataclasses.replace(EnvConfig(), task=task, action_space=action_space, **(overrides or {}))
    results = [run_episode(task, env_cfg, ExpertConfig(), seed, k) for k in range(episodes)]
    steps = sum(r.env_steps for r in results)
    seconds = sum(r.seconds for r in results)
    timing = Counter()
    for r in results:
        timing.update(r.timing)
    step_time = sum(timing.values()) or 1.0
    picks = [s for r in results for s in r.sim_steps["pick"]]
    places = [s for r in results for s in r.sim_steps["place"]]
    return {
        "task": task,
        "action_space": action_space,
        "episodes": episodes,
        "valid_rate": sum(r.invalid is None for r in results) / episodes,
        "env_steps": steps,
        "steps_per_s": steps / seconds if seconds else 0.0,
        "step_only_per_s": steps / sum(timing.values()) if timing else 0.0,
        "sim_steps_per_pick": float(np.mean(picks)) if picks else 0.0,
        "sim_steps_per_place": float(np.mean(places)) if places else 0.0,
        "split": {k.removesuffix("_s"): v / step_time for k, v in sorted(timing.items())},
        "invalid_reasons": dict(Counter(r.invalid for r in results if r.invalid)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    ap.add_argument("--action-space", choices=("xyt", "6dof"), default="xyt")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--env", nargs="*", default=[], metavar="FIELD=VALUE", help="EnvConfig overrides")
    args = ap.parse_args(argv)
    overrides = parse_overrides(args.env)
    rows = []
    info = print_machine()
    print(
        f"{'task':<10}{'steps/s':>9}{'step-only':>10}{'valid':>8}{'sim/pick':>10}{'sim/place':>10}"
        "  physics/render/python"
    )
    for task in args.tasks:
        start = time.perf_counter()
        row = bench_task(task, args.action_space, args.episodes, args.seed, overrides)
        row["wall_s"] = time.perf_counter() - start
        rows.append(row)
        split = "/".join(f"{100 * row['split'].get(k, 0.0):.0f}%" for k in ("physics", "render", "python"))
        print(
            f"{task:<10}{row['steps_per_s']:>9.1f}{row['step_only_per_s']:>10.1f}{100 * row['valid_rate']:>7.0f}%"
            f"{row['sim_steps_per_pick']:>10.0f}{row['sim_steps_per_place']:>10.0f}  {split}"
            + (f"  invalid: {row['invalid_reasons']}" if row["invalid_reasons"] else "")
        )
    meta = {"episodes": args.episodes, "env_overrides": overrides}
    write_json(
        Path(args.out) / f"env_throughput_{args.action_space}.json", {"meta": meta, "results": rows}, info
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
