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
        description="Generate expert transitions by deconstruction (ENVIRONMENTS.md §6) into a dataset file. "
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
