"""Command-line entry points of the learner role: ``asrse3 pretrain`` and ``asrse3 learner``."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path

from common.config import ConfigError, load_config
from common.dataset import DatasetError


def _config_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--config", help="YAML run config")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config override, repeatable"
    )


def _stop_on_signals() -> threading.Event:
    """An event set by SIGINT/SIGTERM, so the loop can finish its step and write a final checkpoint."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def pretrain_main(argv: list[str] | None = None) -> int:
    from learner.pretrain import pretrain

    ap = argparse.ArgumentParser(
        prog="asrse3 pretrain",
        description="Pretrain the agent on an expert dataset (expert-only batches) and write a checkpoint. "
        "Ctrl-C / SIGTERM write a checkpoint and stop; --resume continues it bit for bit.",
    )
    _config_args(ap)
    ap.add_argument("--expert", required=True, help="expert dataset file (asrse3 expert --out)")
    ap.add_argument(
        "--steps", type=int, required=True, help="total gradient steps (a resumed run counts its own)"
    )
    ap.add_argument("--out", required=True, help="checkpoint file to write (and to resume from)")
    ap.add_argument("--resume", action="store_true", help="continue from the checkpoint --out")
    ap.add_argument("--json", action="store_true", help="end with one JSON summary line on stdout")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config, args.set)
        summary = pretrain(
            cfg, args.expert, args.steps, args.out, resume=args.resume, stop=_stop_on_signals()
        )
    except (ConfigError, DatasetError, ValueError) as exc:
        print(f"asrse3 pretrain: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary), flush=True)
    return 130 if summary["interrupted"] else 0


def learner_main(argv: list[str] | None = None) -> int:
    from learner.service import LearnerService

    ap = argparse.ArgumentParser(
        prog="asrse3 learner",
        description="Run the learner service: batches from the replay over Zenoh, weights to the actors, "
        "periodic checkpoints in the run folder. SIGINT/SIGTERM or a control 'stop' end it with a checkpoint.",
    )
    _config_args(ap)
    ap.add_argument("--resume", metavar="CKPT", help="continue from this checkpoint")
    ap.add_argument("--run-dir", help="run folder (default: <run.out_dir>/<run.name>)")
    ap.add_argument("--json", action="store_true", help="end with one JSON summary line on stdout")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s learner %(levelname)s %(message)s")
    try:
        cfg = load_config(args.config, args.set)
        run_dir = Path(args.run_dir) if args.run_dir else Path(cfg.run.out_dir) / cfg.run.name
        service = LearnerService(cfg, run_dir, resume=args.resume)
    except (ConfigError, ValueError) as exc:
        print(f"asrse3 learner: {exc}", file=sys.stderr)
        return 2
    summary = service.run(_stop_on_signals())
    if args.json:
        print(json.dumps(summary), flush=True)
    return 0
