"""Command-line entry points of the actor role (``asrse3 expert``, ``render``, ``actor``, ``eval``; dispatched
lazily by ``common.cli``), and the actor's check of a run's config before ``asrse3 train`` starts it."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

from common.cli import add_config_args, command, load_args_config, role_parser
from common.config import Config, ConfigError
from common.rundir import RunDir


def _import_tasks_quietly() -> None:
    """Import the task table without pybullet's build-time banner, which it prints on stderr at import and
    which would bury a one-line refusal of ``asrse3 train``."""
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
            import actor.env.tasks  # noqa: F401
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _check_task(task: str) -> None:
    _import_tasks_quietly()
    from actor.env.tasks import get_task

    try:
        get_task(task)
    except ValueError as exc:
        raise ConfigError(f"config key 'env.task': {exc}") from exc


def check_config(cfg: Config, run_dir: RunDir) -> None:
    """Refuse a config the actors cannot run: an unknown task (``ConfigError`` naming ``env.task``)."""
    _check_task(cfg.env.task)


def _expert_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        allow_abbrev=False,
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
    add_config_args(ap)
    ap.add_argument("--json", action="store_true", help="end with one JSON summary line on stdout")
    return ap


@command("asrse3 expert")
def expert_main(argv: list[str] | None = None) -> int:
    from actor.expert_gen import generate

    args = _expert_parser().parse_args(argv)
    cfg = load_args_config(args)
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
    if args.json:
        print(json.dumps(summary), flush=True)
    return 130 if summary["interrupted"] else 0


@command("asrse3 render")
def render_main(argv: list[str] | None = None) -> int:
    from actor.env.render import main

    return int(main(argv) or 0)


@command("asrse3 actor")
def actor_main(argv: list[str] | None = None) -> int:
    """``asrse3 actor --config C [--set K=V] --id I|auto [--incarnation K|auto] [--run-dir D] [--policy P]``."""
    from actor.service import ActorService
    from common import identity
    from common.runtime import Stop, run_role

    ap = role_parser(
        "asrse3 actor",
        "run one actor process (docs/design.md §7)",
        run_dir_help="run folder; the actor leaves actors/actor-<id>.<incarnation>.json there",
    )
    ap.add_argument(
        "--id", required=True, help="actor id, or auto: the task rank or the lowest free id (docs/cluster.md)"
    )
    ap.add_argument(
        "--incarnation",
        default="auto",
        help="restart counter, larger on every restart; auto (default): Unix time in ms (docs/cluster.md)",
    )
    ap.add_argument(
        "--policy",
        choices=("learned", "random", "expert"),
        default="learned",
        help="learned (waits for weights), random, or expert (deconstruction episodes)",
    )
    args = ap.parse_args(argv)
    cfg = load_args_config(args)
    run_dir = RunDir(args.run_dir) if args.run_dir else None
    ident = identity.resolve(cfg, args.id, args.incarnation, args.run_dir)

    def make(stop: Stop) -> ActorService:
        service = ActorService(
            cfg, ident.actor_id, ident.incarnation, args.policy, run_dir=run_dir, stop=stop
        )
        service.runtime.push(ident, "close")  # the id claim ends with the role's bounded teardown
        return service

    try:
        return run_role(make, args.json)
    finally:
        ident.close()  # when the service failed to start


@command("asrse3 eval")
def eval_main(argv: list[str] | None = None) -> int:
    """``asrse3 eval --checkpoint CKPT [--task T] [--episodes N] [--workers W] [--seed S] [--json]``."""
    from actor.evaluate import evaluate, format_result

    ap = argparse.ArgumentParser(
        allow_abbrev=False,
        prog="asrse3 eval",
        description="greedy success rate of a checkpoint with a 95 % Wilson interval",
    )
    ap.add_argument("--checkpoint", required=True, help="learner checkpoint file")
    ap.add_argument("--task", help="task id (default: the checkpoint's env.task)")
    ap.add_argument("--episodes", type=int, default=100, help="episodes to run (default 100)")
    ap.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="episode k uses a seed derived from (seed, k)")
    add_config_args(ap)
    ap.add_argument("--json", action="store_true", help="print the result as one JSON line")
    args = ap.parse_args(argv)
    cfg = load_args_config(args) if args.config or args.set else None
    if args.task:
        _check_task(args.task)
    result = evaluate(cfg, args.checkpoint, args.task, args.episodes, args.workers, args.seed)
    print(json.dumps(result) if args.json else format_result(result), flush=True)
    return 0
