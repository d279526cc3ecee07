"""Write ``<run dir>/config.yaml``, the one run config every role of a Slurm job reads (docs/cluster.md).

``python deploy/slurm/prepare_run.py --run-dir D --router tcp/HOST:PORT [--config C] [--expert F] [--set K=V]``

The first submission copies ``--config`` with the ``--set`` overrides applied; a later one (a resumed run)
keeps the folder's own config and applies only the ``--set`` overrides. Every submission points the
transport at this job's router (client mode, no listening) and keeps the replay's log and the expert dataset
in the run folder unless the config names other places. Prints the expert dataset path on stdout, so the
batch script can make the dataset when it does not exist yet.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import yaml

from common.config import ConfigError, load_config


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="prepare_run.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run-dir", required=True, help="run folder on storage every node shares")
    ap.add_argument("--router", required=True, help="this job's router endpoint, e.g. tcp/node17:7447")
    ap.add_argument("--config", help="run config YAML (needed on the first submission)")
    ap.add_argument("--expert", help="expert dataset file (replay.expert_path); made when missing")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    return ap.parse_args(argv)


def prepare(args: argparse.Namespace) -> tuple[Path, str]:
    """Write the run config; returns its path and the expert dataset path."""
    run_dir = Path(args.run_dir).resolve()
    path = run_dir / "config.yaml"
    if path.is_file():
        if args.config:
            print(f"prepare_run: continuing the run in {run_dir} with its config.yaml", file=sys.stderr)
        base: Path | str = path
    elif args.config:
        base = args.config
    else:
        raise ConfigError(f"{run_dir} has no config.yaml yet: the first submission needs --config FILE")
    overrides = list(args.set)
    if args.expert:
        overrides.append(f"replay.expert_path={Path(args.expert).resolve()}")
    data = load_config(base, overrides).to_dict()
    data["transport"].update(mode="client", connect=[args.router], listen=[])
    replay, env, expert = data["replay"], data["env"], data["expert"]
    replay["storage_dir"] = replay["storage_dir"] or str(run_dir / "replay")
    name = f"{env['task']}-{env['action_space']}-{expert['transitions']}.expert"
    replay["expert_path"] = replay["expert_path"] or str(run_dir / "expert" / name)
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"config.yaml.{os.getpid()}.tmp")
    tmp.write_text(yaml.safe_dump(json.loads(json.dumps(data)), sort_keys=False))
    os.replace(tmp, path)
    return path, replay["expert_path"]


def main(argv: list[str] | None = None) -> int:
    try:
        _, expert = prepare(_parse(argv))
    except ConfigError as exc:
        print(f"prepare_run: {exc}", file=sys.stderr)
        return 2
    print(expert)
    return 0


if __name__ == "__main__":
    sys.exit(main())
