"""Can the DDPG learner solve one place? A one-step problem cut from a real 2s episode, trained offline.

    python bench/ddpg_places.py [--updates 2000] [--every 250] [--places 400] [--seed 0]

The expert picks one cube of a 2s scene (seed 100); from that state ``--places`` masked random places are
played in pybullet (drawn from the 4 px pick window around the other cube, where about one in five lands on
its top). The DDPG agent (width 0.125, fp32, lr 1e-3, batch 16, one thread) is trained on those places
alone; every ``--every`` updates the bench plays its greedy place from the same state and prints whether it
succeeds and the mean critic TD loss of the last ``--every`` updates. It isolates the learner from
exploration and from the service: if DDPG cannot learn this, no run of the DQN comparison will. Writes
bench/out/ddpg_places.json. It was a CI test until its 2000 updates took 260 s of the suite.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from report import OUT, print_machine, write_json

from actor.env import expert
from actor.env.env import make
from common.config import load_config
from common.transition import Transition, TransitionBatch
from learner.agent import random_actions
from learner.ddpg import DDPGAgent

SETS = [
    "model.width=0.125",
    "learner.device=cpu",
    "agent.algorithm=ddpg",
    "agent.action_mask=objects",
    "learner.lr=1e-3",
    "learner.precision=fp32",
]


def main() -> None:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    p.add_argument("--updates", type=int, default=2000)
    p.add_argument("--every", type=int, default=250)
    p.add_argument("--places", type=int, default=400)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    info = print_machine()
    cfg = load_config(None, SETS)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)  # two threads were slower on these small convolutions (2-vCPU EPYC)
    env, rng = make("2s", "xyt", seed=100), np.random.default_rng(args.seed)
    rows = []
    try:
        env.reset()
        obs, *_ = env.step(expert.pick_action(env, 0))
        snap, places = env.snapshot(), []
        for _ in range(args.places):
            env.restore(snap)
            action = random_actions(obs.heightmap[None], env.grid, rng, cfg.agent, np.array([False]))[0]
            nxt, reward, _, _ = env.step(action)
            places.append(Transition(obs, action, reward, True, nxt, 0, False))
        data, agent = TransitionBatch.stack(places), DDPGAgent(cfg)
        hit_rate = float(np.mean([t.reward > 0 for t in places]))
        print(f"{len(places)} random places, {hit_rate:.2f} of them on the other cube", flush=True)

        def greedy_succeeds() -> bool:
            env.restore(snap)
            return bool(env.step(agent.act(obs).actions[0])[1] > 0)

        losses, t0 = [], time.monotonic()
        rows.append({"update": 0, "greedy_success": greedy_succeeds(), "td_loss": None, "seconds": 0.0})
        for i in range(1, args.updates + 1):
            batch = data.index(rng.integers(0, len(data), 16))
            losses.append(agent.update(batch)["loss_td/critic"])
            if i % args.every == 0 or i == args.updates:
                row = {
                    "update": i,
                    "greedy_success": greedy_succeeds(),
                    "td_loss": float(np.mean(losses[-args.every :])),
                    "seconds": round(time.monotonic() - t0, 1),
                }
                rows.append(row)
                rate = i / max(row["seconds"], 1e-9)
                eta = (args.updates - i) / rate
                print(
                    f"update {i}/{args.updates}  greedy place {'succeeds' if row['greedy_success'] else 'fails'}"
                    f"  td loss {row['td_loss']:.4f}  {rate:.1f} updates/s  ETA {eta:.0f} s",
                    flush=True,
                )
    finally:
        env.close()
    write_json(OUT / "ddpg_places.json", {"args": vars(args), "hit_rate": hit_rate, "curve": rows}, info)


if __name__ == "__main__":
    main()
