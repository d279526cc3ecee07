"""How fast pretraining fits the expert: greedy agreement with expert actions on training and held-out states.

    python bench/expert_agreement.py --expert bench/out/expert_h4_xyt_10000.ds --heldout H.ds
                                     [--steps 900] [--every 150] [--states 384] [--set KEY=VALUE ...]

Pretrains the default run's agent on ``--expert`` (uniform expert batches, as ``asrse3 pretrain``) and every
``--every`` steps plays the greedy chain on ``--states`` fixed states of each dataset. A state agrees when the
greedy pixel lies within 2 px (Chebyshev) of the expert's and θ is the expert's bin; the pick rate is over
states with an empty hand, the place rate over states holding an object. Several actions can be right (which
cube to pick first), so agreement is a lower bound on accuracy: its use is to compare recipes and to tell
under-fitting (both sets low) from over-fitting (training high, held-out low). Make the held-out set with
``asrse3 expert`` and another ``--seed``. Writes bench/out/expert_agreement.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from report import OUT, print_machine, write_json

from common.config import load_config
from common.transition import Observation, TransitionBatch
from learner.agent import Agent
from learner.algorithms import make_agent
from learner.batches import ExpertBatches, gather, load_expert
from learner.training import configure_torch

ROOT = Path(__file__).resolve().parents[1]
PIXEL_TOLERANCE = 2


def agreement(agent: Agent, states: TransitionBatch) -> dict[str, float]:
    """Shares of ``states`` whose greedy action matches the stored expert action (all, picks, places)."""
    greedy = agent.act(Observation(states.heightmap, states.in_hand, states.holding)).actions
    expert = states.action
    near = np.abs(greedy[:, :2] - expert[:, :2]).max(axis=1) <= PIXEL_TOLERANCE
    agree = near & (greedy[:, 2] == expert[:, 2])
    holding = states.holding.astype(bool)
    shares = {"all": agree, "pick": agree[~holding], "place": agree[holding]}
    return {name: round(float(part.mean()), 3) for name, part in shares.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--expert", required=True, help="expert dataset to pretrain on")
    ap.add_argument("--heldout", required=True, help="expert dataset of the same task, other seed")
    ap.add_argument("--steps", type=int, default=900)
    ap.add_argument("--every", type=int, default=150)
    ap.add_argument("--states", type=int, default=384, help="states measured per dataset")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    args = ap.parse_args(argv)

    info = print_machine()
    train_header, train = load_expert(args.expert)
    _, heldout = load_expert(args.heldout)
    sets = [f"env.task={train_header['task']}", f"env.action_space={train_header['action_space']}", *args.set]
    cfg = load_config(str(ROOT / "deploy/configs/default.yaml"), sets)
    configure_torch(cfg)
    agent = make_agent(cfg)
    rng = np.random.default_rng(0)
    probes = {
        name: gather(data, rng.choice(len(data), min(args.states, len(data)), replace=False))
        for name, data in (("train", train), ("heldout", heldout))
    }
    batches = ExpertBatches(train, cfg.learner.batch_size, cfg.run.seed)
    rows, start = [], time.monotonic()
    for k in range(args.steps):
        metrics = agent.update(batches.batch(k))
        if (k + 1) % args.every == 0 or k + 1 == args.steps:
            row = {"step": k + 1, "seconds": time.monotonic() - start, "loss": metrics["loss"]}
            row |= {name: agreement(agent, states) for name, states in probes.items()}
            rows.append(row)
            eta = row["seconds"] / (k + 1) * (args.steps - k - 1)
            print(
                f"step {k + 1}/{args.steps}  {(k + 1) / row['seconds']:.2f} steps/s  ETA {eta:.0f}s  "
                f"loss {row['loss']:.4f}  train {row['train']}  held-out {row['heldout']}",
                flush=True,
            )
    write_json(OUT / "expert_agreement.json", {"args": vars(args), "rows": rows}, info)
    return 0


if __name__ == "__main__":
    sys.exit(main())
