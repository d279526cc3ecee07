"""How fast pretraining learns the task, judged by the simulator: greedy actions executed from expert states.

    python bench/step_outcome.py --expert data/h4-xyt-10000.expert [--steps 900] [--every 150]
                                 [--episodes 8] [--heldout-seed 1] [--checkpoint-out C] [--out NAME.json] [--set KEY=VALUE ...]

Pretrains the default run's agent on ``--expert`` (uniform expert batches, as ``asrse3 pretrain``) and, at
step 0 and every ``--every`` steps, plays the greedy chain on two sets of expert states and executes each
greedy action in pybullet from the exact simulator state of that expert step (``actor.step_judge``): the
training states come from the first ``--episodes`` expert episodes of the dataset itself (regenerated from
its header's seed, checked against its first rows), the held-out ones from ``--episodes`` episodes of
``--heldout-seed``. An action is right when its outcome has the structure of the expert's next state or of a
later one (so the expert's plan still finishes within its steps left); equivalent actions (a cube grasped
90° away, another interchangeable cube, another spot on free floor) count as right. Reported for picks and
places, with the reasons of the wrong ones, next to the old label agreement (greedy pixel within 2 px and
the expert's θ bin), which counts equivalent actions as wrong. Trains through ``Trainer.train_step``, the
service's batch path, so ``learner.augment`` and ``learner.lr_decay`` act. Writes bench/out/step_outcome.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np
from report import OUT, print_machine, write_json

from actor.expert_gen import episode_seed
from actor.step_judge import Probe, close_probes, episode_probes, score
from common.config import Config, config_from_dict, load_config
from common.transition import Observation
from learner.algorithms import make_agent
from learner.batches import ExpertBatches, load_expert
from learner.checkpoint import save_checkpoint
from learner.training import Trainer, configure_torch

ROOT = Path(__file__).resolve().parents[1]
PIXEL_TOLERANCE = 2
SEED_SPAN = 10_000  # env seeds tried per set, at most (invalid expert episodes are skipped)


def label_agreement(probes: list[Probe], actions: np.ndarray) -> float:
    """Share of ``actions`` within ``PIXEL_TOLERANCE`` px (Chebyshev) of the expert's pixel with its θ bin."""
    expert = np.stack([pr.action for pr in probes])
    near = np.abs(actions[:, :2] - expert[:, :2]).max(axis=1) <= PIXEL_TOLERANCE
    return round(float((near & (actions[:, 2] == expert[:, 2])).mean()), 3)


def measure(agent: Any, probes: list[Probe]) -> dict[str, Any]:
    """The greedy actions of ``agent`` at ``probes`` judged in pybullet (``score``), with label agreement."""
    obs = [pr.obs for pr in probes]
    batch = Observation(
        np.stack([o.heightmap for o in obs]),
        np.stack([o.in_hand for o in obs]),
        np.array([o.holding for o in obs]),
    )
    actions = agent.act(batch).actions
    return score(probes, actions) | {"label": label_agreement(probes, actions)}


def probe_sets(header: dict, episodes: int, heldout_seed: int) -> tuple[Config, dict[str, list[Probe]]]:
    """The dataset's env/expert config and the training and held-out probes (``--episodes`` each)."""
    data_cfg = config_from_dict({"env": header["config"]["env"], "expert": header["config"]["expert"]})
    train_seed = int(header["config"]["seed"])
    sets = {}
    for name, seed in (("train", train_seed), ("heldout", heldout_seed)):
        seeds = (episode_seed(seed, k) for k in range(SEED_SPAN))
        valid = (ep for ep in (episode_probes(data_cfg.env, data_cfg.expert, s) for s in seeds) if ep)
        sets[name] = [pr for ep in islice(valid, episodes) for pr in ep]
    return data_cfg, sets


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--expert", required=True, help="expert dataset (asrse3 expert) to pretrain on")
    ap.add_argument("--steps", type=int, default=900)
    ap.add_argument("--every", type=int, default=150)
    ap.add_argument("--episodes", type=int, default=8, help="expert episodes per state set")
    ap.add_argument("--heldout-seed", type=int, default=1, help="asrse3 expert --seed of the held-out states")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--out", default="step_outcome.json", help="JSON file name in bench/out/")
    ap.add_argument("--checkpoint-out", help="also save the pretrained agent here (for asrse3 eval)")
    args = ap.parse_args(argv)

    info = print_machine()
    header, train = load_expert(args.expert)
    if args.heldout_seed == int(header["config"]["seed"]):
        raise SystemExit(f"--heldout-seed {args.heldout_seed} is the dataset's own seed: choose another")
    _, sets = probe_sets(header, args.episodes, args.heldout_seed)
    first = [pr for pr in sets["train"] if pr.env is sets["train"][0].env]
    if not np.array_equal(np.stack([pr.action for pr in first]), train.action[: len(first)]):
        raise SystemExit(f"{args.expert}: its first episode differs from the one regenerated from its header")
    cfg = load_config(
        str(ROOT / "deploy/configs/default.yaml"),
        [f"env.task={header['task']}", f"env.action_space={header['action_space']}", *args.set],
    )
    configure_torch(cfg)
    agent = make_agent(cfg)
    batches = ExpertBatches(train, cfg.learner.batch_size, cfg.run.seed)
    trainer = Trainer(agent, lambda: None, float("inf"))  # the service's batch path: augmentation, lr decay
    rows, start, loss = [], time.monotonic(), float("nan")
    for k in range(args.steps + 1):
        if k % args.every == 0 or k == args.steps:
            row = {"step": k, "seconds": round(time.monotonic() - start, 1), "loss": loss}
            row |= {name: measure(agent, probes) for name, probes in sets.items()}
            rows.append(row)
            print(_line(row, args.steps), flush=True)
        if k < args.steps:
            loss = trainer.train_step(batches.batch(k))["loss"]
    for probes in sets.values():
        close_probes(probes)
    if args.checkpoint_out:
        save_checkpoint(args.checkpoint_out, cfg, agent.state_dict(), {"step": args.steps, "version": 0})
    states = {name: len(probes) for name, probes in sets.items()}
    write_json(OUT / args.out, {"args": vars(args), "states": states, "rows": rows}, info)
    return 0


def _line(row: dict[str, Any], steps: int) -> str:
    parts = [f"step {row['step']}/{steps}  {row['seconds']:.0f}s  loss {row['loss']:.4f}"]
    for name in ("train", "heldout"):
        m = row[name]
        parts.append(f"{name}: right pick {m['pick']} place {m['place']} (label {m['label']})")
    return "  ".join(parts)


if __name__ == "__main__":
    sys.exit(main())
