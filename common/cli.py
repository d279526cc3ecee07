"""The ``asrse3`` command: a dispatcher that imports each role's CLI lazily, by name.

Roles never import each other (docs/design.md §2); naming them here as strings keeps it that way.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "expert": ("actor.cli:expert_main", "generate expert transitions by deconstruction"),
    "render": ("actor.cli:render_main", "render a task's scene and heightmap to PNG"),
    "eval": ("actor.cli:eval_main", "greedy evaluation of a checkpoint"),
    "actor": ("actor.cli:actor_main", "run one actor process"),
    "pretrain": ("learner.cli:pretrain_main", "pretrain on an expert dataset in one process"),
    "learner": ("learner.cli:learner_main", "run the learner service"),
    "replay": ("replay.cli:replay_main", "run the replay service"),
    "router": ("common.transport:router_main", "run a Zenoh router in-process"),
    "certs": ("common.certs:certs_main", "make the CA, certificates and passwords of the secure profile"),
    "inference": ("actor.inference:inference_main", "serve batched greedy actions to remote actors"),
    "serve": ("actor.serve:serve_main", "serve a trained checkpoint's policy to a robot client"),
    "train": ("common.supervisor:train_main", "run replay, learner and actors on this host"),
    "status": ("common.status:status_main", "print the live picture of a run"),
    "metrics": ("common.metrics:metrics_main", "record a run's stats as TensorBoard files and CSV"),
    "plot": ("common.plot:plot_main", "PNG plots of run folders (several overlay)"),
}


def _usage() -> str:
    lines = ["usage: asrse3 <command> [options]", "", "commands:"]
    lines += [f"  {name:<9} {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"asrse3: unknown command '{name}'\n\n{_usage()}", file=sys.stderr)
        return 2
    module, func = COMMANDS[name][0].split(":")
    result = getattr(importlib.import_module(module), func)(rest)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
