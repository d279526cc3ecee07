"""``asrse3 status``: the live picture of a run, from its liveliness tokens and ``stats/**`` messages, or, for a
run that has finished (nothing alive, a ``summary.json`` in its folder), that summary (``--json``: under
``summary``)."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from common.cli import add_config_args, command
from common.config import Config, TransportConfig, load_config
from common.errors import TransportError, UsageError
from common.keys import Keys
from common.ops.greedy import eval_text, read_evals
from common.progress import phase_text
from common.rundir import RunDir
from common.statkeys import ActorStat, LearnerStat, ReplayStat


def collect(transport: TransportConfig, run: str, seconds: float) -> dict[str, Any]:
    """Listen for ``seconds`` and return the roles alive and each role's latest stats."""
    from common.security import for_role
    from common.transport import open_session
    from common.wire import WireError, decode_stats

    keys = Keys(run)
    session = open_session(for_role(transport, "operator"))
    latest: dict[str, dict[str, Any]] = {}
    episodes: list[dict[str, Any]] = []

    def on_sample(sample: Any) -> None:
        try:
            st = decode_stats(bytes(sample.payload.to_bytes()))
        except WireError:
            return
        if keys.stats_sender(str(sample.key_expr)) != (st.role, st.ident):
            return  # the key is who sent it (Keys.stats_sender); a payload claiming another role is forged
        latest[f"{st.role}/{st.ident}"] = st.data
        if st.role == "actor" and ActorStat.SUCCESS in st.data:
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


def _log_damage(rep: dict[str, Any]) -> str:
    """The replay's segment-log damage found at restore, or "" when there was none."""
    parts = [
        f"{what} {counts}"
        for key, what in (
            (ReplayStat.LOG_DAMAGE, "stretches skipped"),
            (ReplayStat.LOG_TORN, "of them torn tails"),
            (ReplayStat.LOG_MISSING, "segment files missing"),
        )
        if any((counts := rep.get(key, {})).values())
    ]
    if not parts:
        return ""
    return "replay log damage at restore (see the replay's log): " + "  ".join(parts)


def render(picture: dict[str, Any]) -> str:
    """Human-readable lines of what ``collect`` returned."""
    latest, lines = picture["latest"], []
    lines.append(
        "alive:   " + (", ".join(picture["alive"]) or "nothing (is the run up? is --run-dir right?)")
    )
    if rep := latest.get("replay/0"):
        sizes = rep.get(ReplayStat.SIZES, {})
        lines.append(
            f"replay:  expert {sizes.get('expert', '?')}  selfplay {sizes.get('selfplay', '?')}  "
            f"insert {rep.get(ReplayStat.INSERT_RATE, 0):.1f}/s  sample {rep.get(ReplayStat.SAMPLE_RATE, 0):.1f}/s  "
            f"rejected {rep.get(ReplayStat.REJECTED, {})}"
        )
        if ReplayStat.SPI_BAND in rep:
            lo, hi = rep[ReplayStat.SPI_BAND]
            lines.append(
                f"limiter: samples/insert {rep.get(ReplayStat.SAMPLES_PER_INSERT, 0):.2f} (band {lo:.2f}-{hi:.2f})"
                f"  actors {rep.get(ReplayStat.FLOW, '?')}  learner waited {rep.get(ReplayStat.LEARNER_WAIT_S, 0):.0f} s"
                f"  actors held {rep.get(ReplayStat.ACTOR_HOLD_S, 0):.0f} s  episode records {rep.get(ReplayStat.EPISODES, 0)}"
            )
        if damage := _log_damage(rep):
            lines.append(damage)
    if lrn := latest.get("learner/0"):
        phase = phase_text(
            str(lrn.get(LearnerStat.PHASE, "-")),
            int(lrn.get(LearnerStat.STEP, 0)),
            int(lrn.get(LearnerStat.PRETRAIN_STEPS, 0)),
            float(lrn.get(LearnerStat.STEPS_PER_S, 0.0)),
        )
        lines.append(
            f"learner: step {lrn.get(LearnerStat.STEP, '?')}  phase {phase}  "
            f"weights v{lrn.get(LearnerStat.VERSION, '?')}  {lrn.get(LearnerStat.STEPS_PER_S, 0):.2f} steps/s  "
            f"policy lag {lrn.get(LearnerStat.POLICY_LAG, '?')}"
        )
    waiting = sorted(
        k.removeprefix("actor/")
        for k, v in latest.items()
        if k.startswith("actor/") and ActorStat.WAITING in v
    )
    if waiting:
        lines.append(f"actors:  waiting for the learner's self-play weights: {', '.join(waiting)}")
    eps = picture["episodes"]
    if eps:
        rate = sum(bool(e[ActorStat.SUCCESS]) for e in eps) / len(eps)
        lines.append(f"actors:  {len(eps)} episodes in the window, success {rate:.2f}")
    else:
        lines.append("actors:  no episode ended in the window (success –)")
    if evals := picture.get("evals"):
        lines.append(_evals_line(evals))
    return "\n".join(lines)


def _evals_line(evals: list[dict[str, Any]]) -> str:
    """The greedy evaluations of the run (``evals.jsonl``): ``greedy:  after pretraining 1/5 at step 300; ...``."""
    return "greedy:  " + "; ".join(f"{e['label']} {eval_text(e)}" for e in evals)


def render_summary(summary: dict[str, Any]) -> str:
    """Human-readable lines of a finished run's ``summary.json``."""
    learner = summary.get("learner", {})
    return "\n".join(
        [
            f"finished run {summary.get('run_dir', '?')}: {summary.get('outcome', '?')} "
            f"({summary.get('stop_reason', '?')}) after {float(summary.get('seconds', 0)) / 60:.1f} min",
            f"episodes {summary.get('episodes', 0)}  success {float(summary.get('success_rate', 0)):.3f}  "
            f"(last 100: {float(summary.get('success_rate_last_100', 0)):.3f})",
            f"learner: step {learner.get(LearnerStat.STEP, '?')}  weights v{learner.get(LearnerStat.VERSION, '?')}",
            f"restarts {summary.get('restarts', {})}",
            *([_evals_line(summary["greedy_evals"])] if summary.get("greedy_evals") else []),
        ]
    )


def _config(args: argparse.Namespace, parser: argparse.ArgumentParser) -> tuple[Config, RunDir | None]:
    if args.run_dir:
        run_dir = RunDir(args.run_dir)
        if not run_dir.config.is_file():
            raise UsageError(f"'{run_dir.root}' has no {run_dir.config.name}; is it a run folder?")
        return load_config(run_dir.config, args.set), run_dir
    if args.config:
        return load_config(args.config, args.set), None
    parser.error("give --run-dir or --config")
    raise AssertionError  # parser.error exits


@command("asrse3 status")
def status_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        allow_abbrev=False, prog="asrse3 status", description="print the live picture of a run"
    )
    p.add_argument("--run-dir", help="a run folder made by `asrse3 train` (finds its config and endpoint)")
    add_config_args(p)
    p.add_argument("--seconds", type=float, default=3.0, help="how long to listen")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    cfg, run_dir = _config(args, p)
    t = cfg.transport
    transport = TransportConfig(
        mode="client" if t.mode == "client" else "peer",
        connect=t.connect,
        listen=[],
        security=t.security,
        run_secret=t.run_secret,
    )  # secure profile: as the operator (for_role in collect)
    finished = run_dir is not None and run_dir.summary.is_file()
    try:
        picture = collect(transport, cfg.run.name, args.seconds)
    except TransportError:
        if not finished:
            raise
        picture = {"alive": [], "latest": {}, "episodes": []}
    if finished and not picture["alive"]:
        picture["summary"] = json.loads(run_dir.summary.read_text())
        print(json.dumps(picture, default=str) if args.json else render_summary(picture["summary"]))
        return 0
    picture["evals"] = read_evals(run_dir.evals) if run_dir is not None else []
    print(json.dumps(picture, default=str) if args.json else render(picture))
    return 0
