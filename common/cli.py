"""The ``asrse3`` command: a dispatcher that imports each role's CLI lazily, by name, and the scaffolding every
command shares (``--config/--set``, logging set-up, one-line errors).

Roles never import each other (docs/design.md §2); naming them here as strings keeps it that way. A command's
``main(argv)`` is decorated with ``command(prog)``: the project's own errors (``common.errors.Asrse3Error``)
print one line and exit 2, Ctrl-C exits 130, and anything else is a bug that keeps its traceback.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import logging
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

from common.errors import Asrse3Error

if TYPE_CHECKING:
    from common.config import Config

LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"
EXIT_USAGE = 2  # the command refused its input (an Asrse3Error)
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as shells report Ctrl-C

COMMANDS: dict[str, tuple[str, str]] = {
    "expert": ("actor.cli:expert_main", "generate expert transitions by deconstruction"),
    "render": ("actor.cli:render_main", "render a task's scene and heightmap to PNG"),
    "eval": ("actor.cli:eval_main", "greedy evaluation of a checkpoint"),
    "actor": ("actor.cli:actor_main", "run one actor process"),
    "pretrain": ("learner.cli:pretrain_main", "pretrain on an expert dataset in one process"),
    "learner": ("learner.cli:learner_main", "run the learner service"),
    "replay": ("replay.cli:replay_main", "run the replay service"),
    "router": ("common.ops.router:router_main", "run a Zenoh router in-process"),
    "certs": ("common.ops.certs:certs_main", "make the CA, certificates and passwords of the secure profile"),
    "inference": ("actor.inference:inference_main", "serve batched greedy actions to remote actors"),
    "serve": ("actor.serve:serve_main", "serve a trained checkpoint's policy to a robot client"),
    "train": ("common.ops.supervisor:train_main", "run replay, learner and actors on this host"),
    "status": ("common.ops.status:status_main", "print the live picture of a run"),
    "metrics": ("common.ops.metrics:metrics_main", "record a run's stats as TensorBoard files and CSV"),
    "plot": ("common.ops.plot:plot_main", "PNG plots of run folders (several overlay)"),
    "experiment": ("common.ops.experiment:experiment_main", "run one of the paper's experiments"),
}

# Each supervised role's check of the effective config, run by ``asrse3 train`` before it starts any role:
# ``check(cfg, run_dir)`` raises an ``Asrse3Error`` naming the problem.
ROLE_CHECKS: dict[str, str] = {
    "actor": "actor.cli:check_config",
    "learner": "learner.cli:check_config",
    "replay": "replay.cli:check_config",
}

Main = Callable[[list[str] | None], int]


def resolve(target: str) -> Callable:
    """The function named ``module:function`` (imported on demand)."""
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("asrse3")
    except PackageNotFoundError:
        return "unknown (not installed)"


def command(prog: str) -> Callable[[Main], Main]:
    """Decorate a command's ``main(argv)``: an ``Asrse3Error`` becomes ``<prog>: <message>`` on stderr and exit
    code 2, Ctrl-C exit code 130; any other exception is a bug and propagates with its traceback."""

    def wrap(main: Main) -> Main:
        @functools.wraps(main)
        def run(argv: list[str] | None = None) -> int:
            try:
                return int(main(argv) or 0)
            except Asrse3Error as exc:
                print(f"{prog}: {exc}", file=sys.stderr, flush=True)
                return EXIT_USAGE
            except KeyboardInterrupt:
                print(f"{prog}: interrupted", file=sys.stderr, flush=True)
                return EXIT_INTERRUPTED

        return run

    return wrap


def role_parser(prog: str, description: str, *, run_dir_help: str | None = None) -> argparse.ArgumentParser:
    """A parser with the options every role shares: ``--config``, ``--set`` and (when it has a run folder)
    ``--run-dir``; ``--json`` prints the summary as one JSON line at the end."""
    ap = argparse.ArgumentParser(allow_abbrev=False, prog=prog, description=description)
    add_config_args(ap)
    if run_dir_help is not None:
        ap.add_argument("--run-dir", help=run_dir_help)
    ap.add_argument("--json", action="store_true", help="end with one JSON summary line on stdout")
    return ap


def add_config_args(ap: argparse.ArgumentParser, required: bool = False) -> None:
    ap.add_argument("--config", required=required, help="YAML run config (deploy/configs/*.yaml)")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config override, repeatable"
    )


def load_args_config(args: argparse.Namespace) -> Config:
    """The config named by ``--config`` with the ``--set`` overrides (``ConfigError`` names a bad key)."""
    from common.config import load_config

    return load_config(args.config, args.set)


def setup_logging(level: int = logging.INFO) -> None:
    """The log format of every role process (one call per process)."""
    logging.basicConfig(level=level, format=LOG_FORMAT)


def _usage() -> str:
    lines = ["usage: asrse3 <command> [options]   (asrse3 --version)", "", "commands:"]
    lines += [f"  {name:<9} {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version"):
        print(f"asrse3 {version()}")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"asrse3: unknown command '{name}'\n\n{_usage()}", file=sys.stderr)
        return EXIT_USAGE
    return int(command(f"asrse3 {name}")(resolve(COMMANDS[name][0]))(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
