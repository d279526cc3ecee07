"""The masked-random level of a task: success rate of uniformly random actions inside the action mask.

    python bench/masked_random.py --config deploy/configs/dqn-ddpg.yaml --tasks 2s --episodes 300 [--seed 0]

Every action is ``learner.agent.random_actions`` (what ε-exploration draws: a pixel inside the config's
``agent.action_mask``, pick or place reach by the gripper state, θ uniform over the config's bins), played in
pybullet to the episode's end (success, an invalid step or the task's step cap). This is the in-run success of
ε = 1, the level a learner of the DQN comparison (Section 5.1) has to rise clearly above. Prints the machine
and a table (rate, 95 % Wilson interval, mean steps) and writes bench/out/masked_random.json.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from report import OUT, print_machine, write_json

from actor.env.env import make
from common.config import load_config
from learner.agent import random_actions


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of k successes in n trials."""
    p, d = k / n, 1 + z * z / n
    c, h = (p + z * z / (2 * n)) / d, z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def play(config: str, task: str, episodes: int, seed: int) -> dict:
    """``episodes`` masked-random episodes of ``task`` under ``config``'s mask and grid; their outcome."""
    cfg = load_config(config, [f"env.task={task}"])
    env, rng = make(task, cfg.env.action_space, seed=seed, config=cfg.env), np.random.default_rng(seed)
    wins, steps, t0 = 0, [], time.monotonic()
    try:
        for _ in range(episodes):
            obs, done, n, reward = env.reset(), False, 0, 0.0
            while not done:
                action = random_actions(
                    obs.heightmap[None], env.grid, rng, cfg.agent, np.array([obs.holding])
                )
                obs, reward, done, _ = env.step(action[0])
                n += 1
            wins, steps = wins + int(reward > 0), [*steps, n]
    finally:
        env.close()
    lo, hi = wilson(wins, episodes)
    return {
        "task": task,
        "mask": cfg.agent.action_mask,
        "theta_bins": cfg.env.theta_bins,
        "episodes": episodes,
        "successes": wins,
        "rate": wins / episodes,
        "ci95": [lo, hi],
        "mean_steps": float(np.mean(steps)),
        "seconds": time.monotonic() - t0,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="deploy/configs/dqn-ddpg.yaml")
    p.add_argument("--tasks", nargs="+", default=["2s"])
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    print_machine()
    rows = [play(args.config, t, args.episodes, args.seed) for t in args.tasks]
    print("| task | mask | θ bins | episodes | success [95 % CI] | mean steps | s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        lo, hi = r["ci95"]
        print(
            f"| {r['task']} | {r['mask']} | {r['theta_bins']} | {r['episodes']} | {r['successes']}/{r['episodes']}"
            f" = {r['rate']:.3f} [{lo:.3f}–{hi:.3f}] | {r['mean_steps']:.2f} | {r['seconds']:.0f} |"
        )
    write_json(OUT / "masked_random.json", {"config": args.config, "seed": args.seed, "rows": rows})


if __name__ == "__main__":
    main()
