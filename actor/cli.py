"""Command-line entry points of the actor role (``asrse3 expert``, ``asrse3 render``; dispatched lazily)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from common.config import ConfigError, load_config
from common.dataset import DatasetError


def _expert_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="asrse3 expert",
        description="Generate expert transitions by deconstruction (docs/environment.md §6) into a dataset file. "
        "Rerunning with the same arguments resumes an interrupted run; Ctrl-C keeps the finished episodes.",
    )
    ap.add_argument("--task", help="task id, e.g. 5h1 or ramp-h3 (default: env.task of the config)")
    ap.add_argument("--action-space", choices=("xyt", "6dof"), help="default: env.action_space of the config")
    ap.add_argument(
        "--transitions", type=int, help="stop once the file holds this many (default: expert.transitions)"
    )
    ap.add_argument("--workers", type=int, help="worker processes (default: expert.workers)")
    ap.add_argument(
        "--seed", type=int, help="run seed; episode k uses a seed derived from (seed, k) (default: run.seed)"
    )
    ap.add_argument("--out", required=True, help="dataset file to write or resume")
    ap.add_argument("--config", help="YAML run config")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config override, repeatable"
    )
    ap.add_argument("--json", action="store_true", help="end with one JSON summary line on stdout")
    return ap


def expert_main(argv: list[str] | None = None) -> int:
    from actor.expert_gen import generate

    args = _expert_parser().parse_args(argv)
    try:
        cfg = load_config(args.config, args.set)
        env = dataclasses.replace(
            cfg.env, task=args.task or cfg.env.task, action_space=args.action_space or cfg.env.action_space
        )
        cfg = dataclasses.replace(cfg, env=env)
        summary = generate(
            cfg,
            args.out,
            transitions=cfg.expert.transitions if args.transitions is None else args.transitions,
            workers=cfg.expert.workers if args.workers is None else args.workers,
            seed=cfg.run.seed if args.seed is None else args.seed,
        )
    except (ConfigError, DatasetError, ValueError) as exc:
        print(f"asrse3 expert: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary), flush=True)
    return 130 if summary["interrupted"] else 0


def render_main(argv: list[str] | None = None) -> int:
    from actor.env.render import main

    return int(main(argv) or 0)


def actor_main(argv: list[str] | None = None) -> int:
    """``asrse3 actor --config C [--set K=V] --id I --incarnation K [--run-dir D] [--policy P]``."""
    import logging

    from actor.service import ActorService

    ap = argparse.ArgumentParser(prog="asrse3 actor", description="run one actor process (docs/design.md §7)")
    ap.add_argument("--config", help="YAML run config")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--id", type=int, required=True, help="actor id (0..actor.count-1)")
    ap.add_argument("--incarnation", type=int, default=0, help="restart counter, new on every restart")
    ap.add_argument(
        "--run-dir", help="run folder; the actor leaves actors/actor-<id>.<incarnation>.json there"
    )
    ap.add_argument(
        "--policy",
        choices=("learned", "random", "expert"),
        default="learned",
        help="learned (waits for weights), random, or expert (deconstruction episodes)",
    )
    ap.add_argument("--json", action="store_true", help="end with one JSON summary line on stdout")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = load_config(args.config, args.set)
        service = ActorService(cfg, args.id, args.incarnation, args.policy, run_dir=args.run_dir)
    except ValueError as exc:
        print(f"asrse3 actor: {exc}", file=sys.stderr)
        return 2
    service.install_signal_handlers()
    summary = service.run()
    logging.getLogger("asrse3.actor").info("actor %s done: %s", args.id, json.dumps(summary))
    if args.json:
        print(json.dumps(summary), flush=True)
    return 0


def eval_main(argv: list[str] | None = None) -> int:
    """``asrse3 eval --checkpoint CKPT [--task T] [--episodes N] [--workers W] [--seed S] [--json]``."""
    from actor.evaluate import evaluate, format_result

    ap = argparse.ArgumentParser(
        prog="asrse3 eval", description="greedy success rate of a checkpoint with a 95 % Wilson interval"
    )
    ap.add_argument("--checkpoint", required=True, help="learner checkpoint file")
    ap.add_argument("--task", help="task id (default: the checkpoint's env.task)")
    ap.add_argument("--episodes", type=int, default=100, help="episodes to run (default 100)")
    ap.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="episode k uses a seed derived from (seed, k)")
    ap.add_argument("--config", help="YAML config whose env section replaces the checkpoint's")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--json", action="store_true", help="print the result as one JSON line")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config, args.set) if args.config or args.set else None
        result = evaluate(cfg, args.checkpoint, args.task, args.episodes, args.workers, args.seed)
    except ValueError as exc:
        print(f"asrse3 eval: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result) if args.json else format_result(result), flush=True)
    return 0
