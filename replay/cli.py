"""``asrse3 replay --config C [--set a.b=c ...] [--expert FILE]``: run the replay service in this process."""

from __future__ import annotations

import argparse
import logging
import signal

from common.config import load_config
from common.transport import open_session
from replay.service import ReplayService, storage_dir


def replay_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="asrse3 replay", description="run the replay service")
    parser.add_argument("--config", help="run config YAML (defaults when omitted)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key"
    )
    parser.add_argument(
        "--expert", default="", help="expert dataset file to load (overrides replay.expert_path)"
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = load_config(args.config, args.set)
    session = open_session(cfg.transport)
    try:
        service = ReplayService(cfg, session, expert_path=args.expert)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: service.stop.set())
        logging.getLogger("replay").info("replay: storage %s", storage_dir(cfg))
        service.run()
    finally:
        session.close()
    return 0
