"""``asrse3 router``: a Zenoh router in this process, for sites with several hosts (docs/cluster.md)."""

from __future__ import annotations

import argparse
import logging
import os

import zenoh

from common.cli import command, setup_logging
from common.config import TransportConfig
from common.errors import TransportError
from common.runtime import Stop, install_stop_signals
from common.transport import ROUTER_DEFAULT_LISTEN, close_within, open_session

log = logging.getLogger(__name__)

ROUTER_CLOSE_SECONDS = 5.0  # SIGTERM to exit stays under this plus the 0.5 s stop poll


def _open_router_file(path: str) -> zenoh.Session:
    try:
        return zenoh.open(zenoh.Config.from_file(path))
    except zenoh.ZError as exc:
        raise TransportError(f"cannot start a router from the Zenoh config {path}: {exc}") from exc


@command("asrse3 router")
def router_main(argv: list[str] | None = None) -> int:
    """``asrse3 router --listen tcp/0.0.0.0:7447 [--connect E ...]``: a Zenoh router in this process."""
    parser = argparse.ArgumentParser(
        allow_abbrev=False, prog="asrse3 router", description="run a Zenoh router in-process"
    )
    parser.add_argument(
        "--listen", action="append", default=[], help=f"endpoint (default {ROUTER_DEFAULT_LISTEN})"
    )
    parser.add_argument("--connect", action="append", default=[], help="another router's endpoint")
    parser.add_argument("--no-shm", action="store_true", help="turn shared memory off")
    parser.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a Zenoh json5 config instead of the options above, e.g. the secure router's router.json5 "
        "from `asrse3 certs` (docs/security.md)",
    )
    args = parser.parse_args(argv)
    tcfg = TransportConfig(
        mode="router",
        listen=args.listen or [ROUTER_DEFAULT_LISTEN],
        connect=args.connect,
        shared_memory=not args.no_shm,
    )
    setup_logging()
    stop = install_stop_signals(Stop())
    session = _open_router_file(args.zenoh_config) if args.zenoh_config else open_session(tcfg)
    where = f"as configured in {args.zenoh_config}" if args.zenoh_config else ", ".join(tcfg.listen)
    log.info("zenoh router %s listening on %s", session.zid(), where)
    while not stop.wait(0.5):
        pass
    code = stop.outcome.exit_code
    if not close_within(session, ROUTER_CLOSE_SECONDS):
        # A router holds no state, so leaving without the close loses nothing; the normal interpreter exit
        # would drop the session again and block on the same lock.
        log.warning(
            "zenoh router: the session did not close within %.0f s (zenoh's close stalls while clients still "
            "send through the router); exiting without it (%s)",
            ROUTER_CLOSE_SECONDS,
            stop.reason,
        )
        logging.shutdown()
        os._exit(code)
    log.info("zenoh router stopped (%s)", stop.reason)
    return code
