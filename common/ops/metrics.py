"""Durable metrics of a run: every role's ``stats/**`` scalars as TensorBoard event files and a CSV mirror.

Roles may run on different hosts and write no shared files, so one recorder subscribes to the stats every
role already publishes (``common.wire.encode_stats``) and writes them into ``<run dir>/metrics/``:

- ``events.out.tfevents.*``: TensorBoard scalars (``tensorboard --logdir runs/``); one new file per recorder
  start, which TensorBoard reads as the continuation of the same run folder. Tags outside ``HEADLINE``
  (internal counters) are under ``debug/``, so the first page shows the curves a user reads.
- ``scalars.csv``: the same points, one row each (``wall_time, role, id, step, tag, value``), appended.
- ``state.json``: the run-wide episode count and the success window, so a continued run keeps counting.

Steps: the learner's scalars are at its step; the replay's at the latest learner step heard; the actors'
at the run's self-play episode count (the paper's x axis). Tags are ``<role>/<stat>``: e.g.
``learner/loss``, ``learner/loss_td/q1``, ``learner/td_error``, ``learner/q_pred/q1``,
``learner/steps_per_s``, ``learner/policy_lag``, ``replay/sizes/selfplay``, ``replay/insert_rate``,
``replay/samples_per_insert``, ``actor/success``, ``actor/success_rate`` (moving average over
``run.success_window`` episodes), ``actor/length``, ``actor/weight_lag`` (learner version minus the
episode's weights version). ``asrse3 train`` runs the recorder in-process; ``asrse3 metrics`` runs it
alone (a cluster's learner host, say).

Stats are treated as hostile: only finite numbers and booleans under plain key words are kept, nested at
most ``MAX_DEPTH`` deep and ``MAX_SCALARS`` per message; anything else in a message is skipped.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import re
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from common.cli import add_config_args, command, load_args_config, setup_logging
from common.framing import replace_file
from common.rundir import RunDir

log = logging.getLogger(__name__)

CSV_NAME = "scalars.csv"
CSV_FIELDS = ("wall_time", "role", "id", "step", "tag", "value")
STATE_NAME = "state.json"
MAX_SCALARS = 256
MAX_DEPTH = 3
_KEY = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
# Identity fields of an actor's episode result: the CSV's id column and the step already say them.
_ACTOR_SKIP = frozenset({"episode", "incarnation"})
# The tags TensorBoard's first page shows: success, episode length, losses, TD error, samples per insert,
# throughput and replay sizes. Every other tag (counters, limiter internals, log damage) is written under
# ``debug/`` in the event files; the CSV keeps every tag as it is.
HEADLINE = frozenset(
    {
        "actor/success", "actor/success_rate", "actor/length", "actor/reward", "actor/steps_per_s",
        "learner/loss", "learner/td_error", "learner/steps_per_s", "learner/samples_per_s",
        "replay/samples_per_insert", "replay/insert_rate", "replay/sample_rate",
    }
)  # fmt: skip
HEADLINE_PREFIXES = ("learner/loss_", "learner/td_error/", "replay/sizes/")
DEBUG = "debug/"


def tensorboard_tag(tag: str) -> str:
    """``tag`` as the event files hold it: as it is for a ``HEADLINE`` tag, else under ``debug/``."""
    return tag if tag in HEADLINE or tag.startswith(HEADLINE_PREFIXES) else DEBUG + tag


def flatten(data: dict[str, Any], prefix: str = "", depth: int = 0) -> dict[str, float]:
    """The finite numeric leaves of ``data`` as ``{"a/b": value}``; strings, NaN and bad keys are skipped."""
    out: dict[str, float] = {}
    for key, value in data.items():
        if len(out) >= MAX_SCALARS:
            break
        if not isinstance(key, str) or not all(_KEY.match(part) for part in key.split("/")):
            continue
        name = f"{prefix}{key}"
        if isinstance(value, dict) and depth < MAX_DEPTH:
            out.update(flatten(value, f"{name}/", depth + 1))
        elif isinstance(value, list | tuple) and depth < MAX_DEPTH:
            out.update(flatten({str(i): v for i, v in enumerate(value)}, f"{name}/", depth + 1))
        elif isinstance(value, bool | int | float) and math.isfinite(float(value)):
            out[name] = float(value)
    return dict(list(out.items())[:MAX_SCALARS])


class MetricsRecorder:
    """Turns stats messages into TensorBoard and CSV points in ``directory``; thread-safe, append-only.

    ``viz`` (a ``common.viz.Viz``), when given, also gets the run's success rate and episode length."""

    def __init__(
        self, directory: str | Path, window: int = 1000, flush_seconds: float = 5.0, viz: Any = None
    ) -> None:
        from tensorboard.compat.proto.event_pb2 import Event
        from tensorboard.compat.proto.summary_pb2 import Summary
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        self._event, self._summary = Event, Summary

        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.lock = threading.Lock()
        self.viz = viz
        self.flush_seconds = flush_seconds
        state = self._read_state()
        self.episodes = int(state.get("episodes", 0))
        self.recent: deque[float] = deque(state.get("recent", []), maxlen=max(int(window), 1))
        self.learner_step = int(state.get("learner_step", 0))
        self.learner_version = int(state.get("learner_version", 0))
        self.points = self.messages = 0
        self._tb = EventFileWriter(str(self.dir), flush_secs=flush_seconds)
        path = self.dir / CSV_NAME
        new = not path.is_file() or path.stat().st_size == 0
        self._csv_file = open(path, "a", newline="")  # noqa: SIM115 - closed in close()
        self._csv = csv.writer(self._csv_file)
        if new:
            self._csv.writerow(CSV_FIELDS)
        self._last_flush = time.monotonic()

    def _read_state(self) -> dict[str, Any]:
        path = self.dir / STATE_NAME
        try:
            state = json.loads(path.read_text()) if path.is_file() else {}
        except (OSError, ValueError) as exc:
            log.warning("metrics: %s is unreadable (%s); counting episodes from 0", path, exc)
            return {}
        return state if isinstance(state, dict) else {}

    def on_stats(self, role: str, ident: str, wall_time: float, data: dict[str, Any]) -> None:
        """Record one stats message of ``role``/``ident`` sent at ``wall_time`` (seconds since the epoch)."""
        values = flatten(data)
        with self.lock:
            self.messages += 1
            if role == "learner":
                self.learner_step = int(values.pop("step", self.learner_step))
                self.learner_version = int(values.get("version", self.learner_version))
                step = self.learner_step
            elif role == "actor" and "success" in values:
                step = self._on_episode(values)
            else:
                step = self.learner_step
            self._write(role, ident, wall_time, step, values)

    def _on_episode(self, values: dict[str, float]) -> int:
        for key in _ACTOR_SKIP:
            values.pop(key, None)
        self.episodes += 1
        self.recent.append(values["success"])
        values["success_rate"] = sum(self.recent) / len(self.recent)
        if "policy_version" in values:
            values["weight_lag"] = max(self.learner_version - values["policy_version"], 0.0)
        if self.viz is not None:
            curves = {"actors/success_rate": values["success_rate"]}
            if "length" in values:
                curves["actors/episode_length"] = values["length"]
            self.viz.log_curves(curves, self.learner_step)
        return self.episodes

    def _write(self, role: str, ident: str, wall_time: float, step: int, values: dict[str, float]) -> None:
        if not values:
            return
        tags = {f"{role}/{k}": v for k, v in values.items()}
        summary = self._summary(
            value=[self._summary.Value(tag=tensorboard_tag(t), simple_value=v) for t, v in tags.items()]
        )
        self._tb.add_event(self._event(wall_time=wall_time, step=step, summary=summary))
        self._csv.writerows([round(wall_time, 3), role, ident, step, t, repr(v)] for t, v in tags.items())
        self.points += len(tags)

    def _flush(self) -> None:
        self._tb.flush()
        self._csv_file.flush()
        state = {
            "episodes": self.episodes,
            "recent": list(self.recent),
            "learner_step": self.learner_step,
            "learner_version": self.learner_version,
        }
        replace_file(self.dir / STATE_NAME, json.dumps(state).encode())
        self._last_flush = time.monotonic()

    def flush(self) -> None:
        with self.lock:
            self._flush()

    def flush_if_due(self) -> None:
        """Flush (and fsync the state file) when ``flush_seconds`` have passed: called from the owner's loop,
        never from the Zenoh callback that feeds ``on_stats``, which must not block on the disk."""
        if time.monotonic() - self._last_flush >= self.flush_seconds:
            self.flush()

    def close(self) -> None:
        with self.lock:
            if self._csv_file.closed:
                return
            self._flush()
            self._tb.close()
            self._csv_file.close()
        if self.viz is not None:
            self.viz.close()


def subscribe(session: Any, keys: Any, recorder: MetricsRecorder) -> Any:
    """Feed every ``stats/**`` message of the run to ``recorder``; returns the subscriber (undeclare it)."""
    from common.wire import WireError, decode_stats

    def on_sample(sample: Any) -> None:
        try:
            st = decode_stats(bytes(sample.payload.to_bytes()))
        except WireError as exc:
            log.debug("metrics: ignored a bad stats message: %s", exc)
            return
        if keys.stats_sender(str(sample.key_expr)) != (st.role, st.ident):
            log.debug("metrics: ignored stats of %s/%s sent on %s", st.role, st.ident, sample.key_expr)
            return  # the key is who sent it (Keys.stats_sender), not what the payload claims
        recorder.on_stats(st.role, st.ident, st.time, st.data)

    return session.declare_subscriber(keys.stats_all, on_sample)


@command("asrse3 metrics")
def metrics_main(argv: list[str] | None = None) -> int:
    """``asrse3 metrics``: record a run's stats into ``<run dir>/metrics`` until Ctrl-C or SIGTERM."""
    from common.keys import Keys
    from common.runtime import Stop, install_stop_signals
    from common.security import for_role
    from common.transport import open_session

    p = argparse.ArgumentParser(
        allow_abbrev=False,
        prog="asrse3 metrics",
        description="record every role's stats of a run as TensorBoard event files and CSV "
        "(<run dir>/metrics); `asrse3 train` does this itself",
    )
    add_config_args(p, required=True)
    p.add_argument("--run-dir", required=True, help="the run folder the metrics go into")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after this long (default: until stopped)")
    args = p.parse_args(argv)
    cfg = load_args_config(args)
    setup_logging()
    stop = install_stop_signals(Stop())
    recorder = MetricsRecorder(RunDir(args.run_dir).metrics, cfg.run.success_window)
    session = open_session(for_role(cfg.transport, "operator"))
    sub = subscribe(session, Keys(cfg.run.name), recorder)
    print(f"asrse3 metrics: recording run '{cfg.run.name}' into {recorder.dir}", flush=True)
    try:
        deadline = time.monotonic() + args.seconds if args.seconds else float("inf")
        while not stop.wait(min(1.0, max(deadline - time.monotonic(), 0.0))) and time.monotonic() < deadline:
            recorder.flush_if_due()
    finally:
        sub.undeclare()
        session.close()
        recorder.close()
    print(f"asrse3 metrics: {recorder.points} points, {recorder.episodes} episodes in total", flush=True)
    return 0
