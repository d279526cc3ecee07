"""``asrse3 status``: the live picture of a run, from its liveliness tokens and ``stats/**`` messages."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from common.config import TransportConfig, load_config
from common.keys import Keys


def collect(transport: TransportConfig, run: str, seconds: float) -> dict[str, Any]:
    """Listen for ``seconds`` and return the roles alive and each role's latest stats."""
    from common.transport import open_session
    from common.wire import WireError, decode_stats

    keys = Keys(run)
    session = open_session(transport)
    latest: dict[str, dict[str, Any]] = {}
    episodes: list[dict[str, Any]] = []

    def on_sample(sample: Any) -> None:
        try:
            st = decode_stats(bytes(sample.payload.to_bytes()))
        except WireError:
            return
        latest[f"{st.role}/{st.ident}"] = st.data
        if st.role == "actor" and "success" in st.data:
            episodes.append(st.data)

    sub = session.declare_subscriber(keys.stats_all, on_sample)
    try:
        time.sleep(seconds)
        alive = sorted(
            str(r.ok.key_expr).removeprefix(keys.prefix + "/alive/")
            for r in session.liveliness().get(keys.alive_all, timeout=2.0)
            if r.ok is not None
        )
    finally:
        sub.undeclare()
        session.close()
    return {"alive": alive, "latest": dict(latest), "episodes": list(episodes)}


def render(picture: dict[str, Any]) -> str:
    """Human-readable lines of what ``collect`` returned."""
    latest, lines = picture["latest"], []
    lines.append(
        "alive:   " + (", ".join(picture["alive"]) or "nothing (is the run up? is --run-dir right?)")
    )
    if rep := latest.get("replay/0"):
        sizes = rep.get("sizes", {})
        lines.append(
            f"replay:  expert {sizes.get('expert', '?')}  selfplay {sizes.get('selfplay', '?')}  "
            f"insert {rep.get('insert_rate', 0):.1f}/s  sample {rep.get('sample_rate', 0):.1f}/s  "
            f"rejected {rep.get('rejected', {})}"
        )
    if lrn := latest.get("learner/0"):
        lines.append(
            f"learner: step {lrn.get('step', '?')}  phase {lrn.get('phase', '?')}  weights v{lrn.get('version', '?')}  "
            f"{lrn.get('steps_per_s', 0):.2f} steps/s  policy lag {lrn.get('policy_lag', '?')}"
        )
    eps = picture["episodes"]
    if eps:
        rate = sum(bool(e["success"]) for e in eps) / len(eps)
        lines.append(f"actors:  {len(eps)} episodes in the window, success {rate:.2f}")
    return "\n".join(lines)


def status_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="asrse3 status", description="print the live picture of a run")
    p.add_argument("--run-dir", help="a run folder made by `asrse3 train` (finds its config and endpoint)")
    p.add_argument(
        "--config", help="run config (for cluster runs: its transport section says where to connect)"
    )
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--seconds", type=float, default=3.0, help="how long to listen")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.run_dir:
        run_dir = Path(args.run_dir)
        if not (run_dir / "config.yaml").is_file():
            print(f"asrse3 status: '{run_dir}' has no config.yaml; is it a run folder?", file=sys.stderr)
            return 2
        cfg = load_config(run_dir / "config.yaml", args.set)
    elif args.config:
        cfg = load_config(args.config, args.set)
    else:
        p.error("give --run-dir or --config")
    t = cfg.transport
    transport = TransportConfig(mode="client" if t.mode == "client" else "peer", connect=t.connect, listen=[])
    picture = collect(transport, cfg.run.name, args.seconds)
    print(json.dumps(picture, default=str) if args.json else render(picture))
    return 0
