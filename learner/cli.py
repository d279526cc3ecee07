"""Command-line entry points of the learner role (``asrse3 pretrain``, ``asrse3 learner``), and the learner's
check of a run's config before ``asrse3 train`` starts it."""

from __future__ import annotations

import json
from pathlib import Path

from common.cli import command, load_args_config, role_parser
from common.config import Config, ConfigError
from common.errors import UsageError
from common.rundir import RunDir


def check_config(cfg: Config, run_dir: RunDir) -> None:
    """Refuse what would fail once the learner runs: a device this host lacks, pretraining without an expert
    dataset, and continuing a run whose checkpoint was made for other networks than this config builds."""
    from learner.checkpoint import CheckpointError, check_arch, read_header
    from learner.optim import resolve_device

    resolve_device(cfg.learner.device)
    if cfg.learner.pretrain_steps > 0 and not cfg.replay.expert_path:
        raise ConfigError(
            f"learner.pretrain_steps is {cfg.learner.pretrain_steps} but there is no expert dataset: give "
            f"--expert FILE (made by `asrse3 expert --task {cfg.env.task} --out FILE`) or "
            "--set learner.pretrain_steps=0"
        )
    if run_dir.checkpoint.is_file():
        try:
            check_arch(read_header(run_dir.checkpoint), cfg)
        except CheckpointError as exc:
            raise CheckpointError(
                f"cannot continue the run in {run_dir.root}: {exc}; use the run's model settings or another --run-dir"
            ) from exc


@command("asrse3 pretrain")
def pretrain_main(argv: list[str] | None = None) -> int:
    from common.runtime import Stop, install_stop_signals
    from learner.pretrain import pretrain

    ap = role_parser(
        "asrse3 pretrain",
        "Pretrain the agent on an expert dataset (expert-only batches) and write a checkpoint. "
        "Ctrl-C / SIGTERM write a checkpoint and stop; --resume continues it bit for bit.",
    )
    ap.add_argument("--expert", required=True, help="expert dataset file (asrse3 expert --out)")
    ap.add_argument(
        "--steps", type=int, required=True, help="total gradient steps (a resumed run counts its own)"
    )
    ap.add_argument("--out", required=True, help="checkpoint file to write (and to resume from)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="continue from the checkpoint --out")
    mode.add_argument("--force", action="store_true", help="overwrite the checkpoint --out if it exists")
    args = ap.parse_args(argv)
    cfg = load_args_config(args)
    if Path(args.out).exists() and not (args.resume or args.force):
        raise UsageError(f"checkpoint '{args.out}' exists: --resume continues it, --force overwrites it")
    stop = install_stop_signals(Stop())
    summary = pretrain(cfg, args.expert, args.steps, args.out, resume=args.resume, stop=stop)
    if args.json:
        print(json.dumps(summary), flush=True)
    return 130 if summary["interrupted"] else 0


@command("asrse3 learner")
def learner_main(argv: list[str] | None = None) -> int:
    from common.runtime import run_role
    from learner.service import LearnerService

    ap = role_parser(
        "asrse3 learner",
        "Run the learner service: batches from the replay over Zenoh, weights to the actors, periodic "
        "checkpoints in the run folder. SIGINT/SIGTERM or a control 'stop' end it with a checkpoint.",
        run_dir_help="run folder (default: <run.out_dir>/<run.name>)",
    )
    ap.add_argument("--resume", metavar="CKPT", help="continue from this checkpoint")
    args = ap.parse_args(argv)
    cfg = load_args_config(args)
    run_dir = RunDir.for_config(cfg, args.run_dir)
    return run_role(lambda stop: LearnerService(cfg, run_dir, resume=args.resume, stop=stop), args.json)
