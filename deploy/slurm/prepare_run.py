"""Write ``<run dir>/config.yaml``, the one run config every role of a Slurm job reads (docs/cluster.md).

``python deploy/slurm/prepare_run.py --run-dir D --router tcp/HOST:PORT [--config C] [--expert F] [--set K=V]
[--secure DIR --actors N] [--inference N]``

The first submission copies ``--config`` with the ``--set`` overrides applied; a later one (a resumed run)
keeps the folder's own config and applies only the ``--set`` overrides. Every submission points the
transport at this job's router (client mode, no listening) and keeps the replay's log and the expert dataset
in the run folder unless the config names other places. ``--secure DIR`` (a ``tls/`` router) turns the
secure profile on with the ``asrse3 certs`` folder DIR and checks that it holds every user's files;
``--inference N`` > 0 makes the actors remote (``actor.inference: remote``). Prints the expert dataset path
on stdout, so the batch script can make the dataset when it does not exist yet.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import yaml

from common.cli import add_config_args, command
from common.config import ConfigError, load_config
from common.framing import replace_file
from common.rundir import RunDir


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        allow_abbrev=False, prog="prepare_run.py", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--run-dir", required=True, help="run folder on storage every node shares")
    ap.add_argument("--router", required=True, help="this job's router endpoint, e.g. tcp/node17:7447")
    add_config_args(ap)  # --config is needed on the first submission only
    ap.add_argument("--expert", help="expert dataset file (replay.expert_path); made when missing")
    ap.add_argument("--secure", metavar="DIR", help="secure profile with the `asrse3 certs` folder DIR")
    ap.add_argument("--actors", type=int, default=0, help="actor ids 0..N-1 need credentials (--secure)")
    ap.add_argument("--inference", type=int, default=0, help="inference servers; > 0: remote-mode actors")
    return ap.parse_args(argv)


def _secure(transport: dict, secrets: Path, router: str, users: list[str]) -> None:
    """Turn the secure profile on in ``transport``; a ``ConfigError`` names a missing file or a port that
    differs from the one ``router.json5`` listens on."""
    if not router.startswith("tls/"):
        raise ConfigError(f"the secure profile needs a tls/ router endpoint, got {router}")
    need = ["ca.pem", "router.json5", *(f"{u}.{ext}" for u in users for ext in ("pem", "key", "password"))]
    missing = [n for n in need if not (secrets / n).is_file()]
    if missing:
        raise ConfigError(
            f"--secure {secrets} lacks {', '.join(missing[:6])}{' ...' if len(missing) > 6 else ''}: make the "
            "folder with `asrse3 certs --out DIR --actors N --router-host <router node>` (docs/security.md)"
        )
    text = (secrets / "router.json5").read_text()
    listen = json.loads("\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("//")))
    port = router.rsplit(":", 1)[1]
    endpoints = listen.get("listen", {}).get("endpoints", [])
    if not any(str(e).endswith(f":{port}") for e in endpoints):
        raise ConfigError(f"{secrets}/router.json5 listens on {endpoints}, not port {port}: pass --port")
    transport["security"].update(enabled=True, dir=str(secrets), user="")


def _roles(data: dict, args: argparse.Namespace, run_dir: RunDir) -> None:
    """The launcher's own keys: transport (open or secure profile), actor mode, the replay's storage."""
    data["transport"].update(mode="client", connect=[args.router], listen=[])
    if args.inference > 0:
        data["actor"]["inference"] = "remote"
    elif data["actor"]["inference"] == "remote":
        raise ConfigError("actor.inference is remote but no inference server would run: pass --inference N")
    if args.secure:
        users = ["replay", "learner", *(["inference"] if args.inference > 0 else [])]
        users += [f"actor-{i}" for i in range(args.actors)]
        _secure(data["transport"], Path(args.secure).resolve(), args.router, users)
    elif data["transport"]["security"]["enabled"]:
        d = data["transport"]["security"]["dir"]
        raise ConfigError(f"{run_dir.root} runs the secure profile: submit with --secure {d or 'DIR'}")
    replay, env, expert = data["replay"], data["env"], data["expert"]
    replay["storage_dir"] = replay["storage_dir"] or str(run_dir.replay)
    dataset = run_dir.expert_dataset(env["task"], env["action_space"], expert["transitions"])
    replay["expert_path"] = replay["expert_path"] or str(dataset)


def prepare(args: argparse.Namespace) -> tuple[Path, str]:
    """Write the run config; returns its path and the expert dataset path."""
    run_dir = RunDir(Path(args.run_dir).resolve())
    path = run_dir.config
    if path.is_file():
        if args.config:
            print(f"prepare_run: continuing the run in {run_dir.root} with its {path.name}", file=sys.stderr)
        base: Path | str = path
    elif args.config:
        base = args.config
    else:
        raise ConfigError(f"{run_dir.root} has no {path.name} yet: the first submission needs --config FILE")
    overrides = list(args.set)
    if args.expert:
        overrides.append(f"replay.expert_path={Path(args.expert).resolve()}")
    data = load_config(base, overrides).to_dict()
    _roles(data, args, run_dir)
    run_dir.create()
    replace_file(path, yaml.safe_dump(json.loads(json.dumps(data)), sort_keys=False).encode())
    return path, data["replay"]["expert_path"]


@command("prepare_run")
def main(argv: list[str] | None = None) -> int:
    _, expert = prepare(_parse(argv))
    print(expert)
    return 0


if __name__ == "__main__":
    sys.exit(main())
