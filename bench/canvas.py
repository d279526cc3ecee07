"""Does a smaller q1 canvas learn as well per update? Loss and fit on expert batches per ``model.canvas``.

Every canvas trains from the same seed on the same stream of expert batches (``ExpertBatches``: batch k
depends only on the seed and k) with the default run's recipe (``deploy/configs/default.yaml``), so the
loss curves compare per update; the seconds per update come from the same run. After training, ``fit`` is
the share of the dataset's rows where the greedy pick/place pixel is the expert's (a fit measure on training
rows, not a success rate).

    asrse3 expert --task h4 --transitions 256 --out /tmp/h4-256.expert
    python bench/canvas.py --expert /tmp/h4-256.expert --canvases 128,112,96 --steps 200

Timings taken on a shared machine are noisy; compare within one run.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from report import OUT, print_machine, write_json

from common.config import load_config
from common.transition import Observation, TransitionBatch
from learner.agent import Agent
from learner.batches import ExpertBatches, load_expert
from learner.optim import apply_threads

CONFIG = Path(__file__).resolve().parents[1] / "deploy/configs/default.yaml"


def pixel_fit(agent: Agent, data: TransitionBatch) -> float:
    """Share of rows whose greedy q1 pixel (selected head) is the stored action's pixel."""
    obs = Observation(
        np.asarray(data.heightmap, np.float32), np.asarray(data.in_hand, np.float32), data.holding
    )
    actions = agent.act(obs).actions
    return float(np.mean((actions[:, :2] == data.action[:, :2]).all(axis=1)))


def train_one(canvas: int, data, steps: int, overrides: list[str]) -> dict:
    """``steps`` updates from seed 0 with ``model.canvas=canvas``; the loss curve, s/update and the fit."""
    cfg = load_config(CONFIG, [f"model.canvas={canvas}", *overrides])
    torch.manual_seed(cfg.run.seed)
    agent = Agent(cfg)
    batches = ExpertBatches(data, cfg.learner.batch_size, cfg.run.seed)
    losses, times = [], []
    for k in range(steps):
        batch = batches.batch(k)
        t = time.perf_counter()
        losses.append(agent.update(batch)["loss"])
        times.append(time.perf_counter() - t)
    tail = max(1, steps // 10)
    return {
        "canvas": agent.nets.spec.canvas,
        "loss_first": float(np.mean(losses[:tail])),
        "loss_last": float(np.mean(losses[-tail:])),
        "losses": losses,
        "seconds_per_step": float(np.median(times)),
        "fit": pixel_fit(agent, data),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--expert", required=True, help="expert dataset (asrse3 expert)")
    p.add_argument("--canvases", default="128,112,96")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    p.add_argument("--out", default=str(OUT))
    args = p.parse_args(argv)
    info = print_machine()
    apply_threads(load_config(CONFIG, args.set), actors_busy=False)
    _, data = load_expert(args.expert)
    print(f"# {len(data)} expert rows, {args.steps} updates, {torch.get_num_threads()} threads, {args.set}")
    print(f"{'canvas':>6} {'loss first':>10} {'loss last':>10} {'fit':>6} {'s/update':>9}")
    rows = []
    for canvas in (int(c) for c in args.canvases.split(",")):
        r = train_one(canvas, data, args.steps, args.set)
        rows.append(r)
        print(
            f"{r['canvas']:>6} {r['loss_first']:>10.4f} {r['loss_last']:>10.4f} {r['fit']:>6.3f} "
            f"{r['seconds_per_step']:>9.4f}",
            flush=True,
        )
    path = Path(args.out) / f"canvas-{time.strftime('%Y%m%d-%H%M%S')}.json"
    write_json(path, {"expert": args.expert, "steps": args.steps, "overrides": args.set, "rows": rows}, info)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
