"""``asrse3 train``: replay, learner and N actors on this host as supervised subprocesses (docs/design.md §1, §9).

The supervisor writes the resolved config into the run folder, starts every role with the same CLI the
cluster uses, and holds the Zenoh session the one-host peers meet through (they connect to its loopback
endpoint and find each other by gossip). It restarts a role that dies — an actor with a new incarnation, the
replay (which restores from its segment log), the learner with ``--resume`` from its latest checkpoint —,
stops everything when the budget (episodes or minutes) is spent or on Ctrl-C, and leaves ``summary.json``
with the outcome and the success curve next to the logs and checkpoints (the layout is ``common.rundir``).

Before any role starts, ``check_run`` refuses what cannot work (actor count, each role's ``check_config``:
task name, expert dataset, model vs the checkpoint of a continued run) with one line. A role's exit code is
read as a ``common.runtime.RunOutcome``: a role that refused its configuration (exit 2) or died
``MAX_RESTARTS`` times stops the run as ``failed``, with the last lines of its log on the console; the
supervisor's own exit code is its outcome's (0 finished or stopped, 1 failed, 130 interrupted).
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
import zenoh

from common.cli import EXIT_USAGE, ROLE_CHECKS, add_config_args, command, resolve
from common.config import Config, load_config
from common.episodes import read_episodes, success_curve
from common.errors import UsageError
from common.identity import next_incarnation
from common.keys import Keys
from common.ops.greedy import AFTER_PRETRAINING, AT_THE_END, END_TIMEOUT_S, GreedyEvals, eval_text, read_evals
from common.ops.metrics import MetricsRecorder
from common.ops.plot import plot_runs
from common.ops.webviewer import VIEWER_MODES, Viewer, prepare_viz
from common.progress import PretrainClock, Progress, format_seconds, phase_text
from common.rundir import RunDir
from common.runtime import TEARDOWN_SECONDS, RunOutcome, Stop, install_stop_signals
from common.security import make_run_secret, run_secret_path
from common.statkeys import ActorStat, LearnerStat
from common.transport import free_port

__all__ = ["RunStats", "Supervisor", "free_port", "prepare_run", "train_main", "write_summary"]

MAX_RESTARTS = 5
LOG_TAIL_LINES = 12  # lines of a failed role's log shown on the console
# On one host the actors yield the CPU to the learner: with few cores, full-speed actors would starve it.
ACTOR_NICE = 10
STATUS_SECONDS = 2.0  # how often the viewer's status panel is refreshed


_LIBC = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
_PR_SET_PDEATHSIG = 1


def _die_with_supervisor() -> None:
    """In the child before exec: SIGTERM when the supervisor dies, even by SIGKILL (Linux prctl)."""
    _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


@dataclass
class Role:
    """One supervised process: its command line, log file and restart history."""

    name: str  # "replay", "learner", "actor-3"
    argv: list[str]
    log_path: Path
    nice: int = 0
    actor_id: int | None = None  # actors only: each start takes the next incarnation of this id
    proc: subprocess.Popen | None = None
    incarnation: int = 0
    restarts: int = 0
    exit_codes: list[int] = field(default_factory=list)

    def start(self, extra: list[str]) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "ab")  # noqa: SIM115 - owned by the child for its lifetime
        log.write(f"\n=== start {self.name} incarnation {self.incarnation} at {time.ctime()} ===\n".encode())
        log.flush()
        self.proc = subprocess.Popen(
            self.argv + extra,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            preexec_fn=_die_with_supervisor if sys.platform == "linux" else None,
        )
        if self.nice:
            os.setpriority(os.PRIO_PROCESS, self.proc.pid, self.nice)
            # Each role leads its own session, hence (with sched_autogroup) its own scheduling group, where
            # a process's nice value only ranks it against its group: the group's nice is what counts.
            try:
                Path(f"/proc/{self.proc.pid}/autogroup").write_text(str(self.nice))
            except OSError:
                pass
        log.close()

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def log_tail(self, lines: int = LOG_TAIL_LINES) -> list[str]:
        """The last ``lines`` lines of this role's log (its latest incarnation's output)."""
        try:
            with open(self.log_path, "rb") as f:
                f.seek(max(0, f.seek(0, os.SEEK_END) - 64 * 1024))
                text = f.read().decode(errors="replace")
        except OSError:
            return []
        return [line for line in text.splitlines() if line.strip()][-lines:]


class RunStats:
    """What the supervisor hears on ``stats/**``: self-play episode results (expert actors' demonstrations
    are not counted) and the latest learner/replay stats. Lossy (stats use DROP): the live progress line
    uses it, ``summary.json``'s curve comes from the durable episode records."""

    def __init__(self, window: int = 100) -> None:
        self.lock = threading.Lock()
        self.episodes = 0
        self.successes = 0
        self.recent: deque[float] = deque(maxlen=window)
        self.latest: dict[str, dict[str, Any]] = {}
        # the last learner stats of each phase the learner entered and left since the last take
        self.left: list[dict[str, Any]] = []

    def on_stats(self, role: str, ident: str, data: dict[str, Any]) -> None:
        with self.lock:
            key = f"{role}/{ident}"
            before = self.latest.get(key)
            if key == "learner/0" and before and before.get(LearnerStat.PHASE) != data.get(LearnerStat.PHASE):
                self.left.append(before)
            self.latest[key] = data
            if role == "actor" and ActorStat.SUCCESS in data and data.get(ActorStat.POLICY) != "expert":
                success = bool(data[ActorStat.SUCCESS])
                self.episodes += 1
                self.successes += int(success)
                self.recent.append(float(success))

    def snapshot(self) -> dict[str, Any]:
        with self.lock:
            learner = self.latest.get("learner/0", {})
            replay = self.latest.get("replay/0", {})
            return {
                "episodes": self.episodes,
                "success_rate": self.successes / self.episodes if self.episodes else 0.0,
                "success_rate_window": sum(self.recent) / len(self.recent) if self.recent else 0.0,
                "learner": learner,
                "replay": replay,
            }

    def take_left_phases(self) -> list[dict[str, Any]]:
        """The last learner stats of each phase the learner left since the previous call, oldest first: a
        pretraining shorter than the progress line's tick still gets its line and its greedy evaluation."""
        with self.lock:
            left, self.left = self.left, []
        return left


def open_recorder(cfg: Any, run_root: str | Path) -> MetricsRecorder:
    """The recorder ``asrse3 train`` runs: into ``<run>/metrics``, and into Rerun when ``viz.enabled``."""
    from common.viz import Viz  # rerun is imported only when a run records

    viz = Viz(cfg.viz, cfg.run.name, "supervisor") if cfg.viz.enabled else None
    return MetricsRecorder(RunDir(run_root).metrics, cfg.run.success_window, viz=viz)


def finish(recorder: MetricsRecorder, run_root: str | Path, window: int) -> None:
    """Close ``recorder`` and write the run's plots next to its metrics (a plot failure costs one line)."""
    recorder.close()
    try:
        paths = plot_runs([run_root], recorder.dir, window)
    except (OSError, ValueError) as exc:
        print(f"asrse3: no plots for {run_root}: {exc}", file=sys.stderr)
        return
    print(f"asrse3: plots in {', '.join(str(p) for p in paths)}", file=sys.stderr)


def _role_argv(command: str, run_dir: RunDir) -> list[str]:
    return [
        sys.executable,
        "-m",
        "common.cli",
        command,
        "--config",
        str(run_dir.config),
        "--run-dir",
        str(run_dir.root),
    ]


def _open_hub(cfg: Config, port: int, run_secret: str) -> zenoh.Session:
    """The run's router: every role is its client, so each message has one route that cannot be missing.
    (With peers meeting by gossip, a run once lost the actor-learner link: the actor waited for weights for
    good while both kept their links to the hub, which as a peer does not forward between peers.)"""
    from common.config import TransportConfig
    from common.transport import open_session

    t = cfg.transport
    return open_session(
        TransportConfig(
            mode="router",
            listen=[f"tcp/127.0.0.1:{port}"],
            shared_memory=t.shared_memory,
            shm_pool_mb=t.shm_pool_mb,
            run_secret=run_secret,
        )
    )


def prepare_run(cfg: Config, run_dir: RunDir, hub_port: int) -> Path:
    """Write the config every role reads: this run's, with transport pointed at the supervisor's hub and a
    fresh run secret (``common.security.make_run_secret``: only this user can join the run's sessions)."""
    run_dir.create()
    data = cfg.to_dict()
    data["transport"]["mode"] = "client"
    data["transport"]["connect"] = [f"tcp/127.0.0.1:{hub_port}"]
    data["transport"]["listen"] = []
    data["transport"]["run_secret"] = str(make_run_secret(run_secret_path(run_dir.root)))
    data["replay"]["storage_dir"] = data["replay"]["storage_dir"] or str(run_dir.replay)
    run_dir.config.write_text(yaml.safe_dump(json.loads(json.dumps(data)), sort_keys=False))
    run_dir.endpoint.write_text(f"tcp/127.0.0.1:{hub_port}\n")
    return run_dir.config


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        allow_abbrev=False, prog="asrse3 train", description="run replay, learner and actors on this host"
    )
    add_config_args(p, required=True)
    p.add_argument("--actors", type=int, help="number of actor processes (actor.count, at least 1)")
    p.add_argument("--episodes", type=int, default=0, help="stop after this many self-play episodes in total")
    p.add_argument("--minutes", type=float, default=0.0, help="stop after this much wall time")
    p.add_argument("--run-dir", help="run folder (default <run.out_dir>/<run.name>)")
    p.add_argument("--expert", help="expert dataset file for the replay (replay.expert_path)")
    p.add_argument(
        "--viewer",
        nargs="?",
        const="auto",
        choices=VIEWER_MODES,
        help="serve the run to a Rerun viewer: desktop (spawned), web (a url to open; the default without a "
        "display) or auto",
    )
    p.add_argument(
        "--rerun-save",
        nargs="?",
        const="",
        metavar="RRD",
        help="record Rerun data to .rrd files (default <run dir>/recordings/) instead of a viewer",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line at the end")
    return p.parse_args(argv)


def _effective_config(args: argparse.Namespace) -> Config:
    overrides = list(args.set)
    if args.actors is not None:
        overrides.append(f"actor.count={args.actors}")
    if args.expert:
        overrides.append(f"replay.expert_path={Path(args.expert).resolve()}")
    return load_config(args.config, overrides)


def check_run(cfg: Config, run_dir: RunDir, episodes: int, minutes: float) -> None:
    """Everything ``asrse3 train`` can refuse before it starts a role: the budget, the actor count, and each
    role's own check (``common.cli.ROLE_CHECKS``: task name, expert dataset, model vs checkpoint)."""
    if cfg.actor.count < 1:
        raise UsageError(f"--actors / actor.count must be at least 1, got {cfg.actor.count}")
    if episodes < 0 or minutes < 0:
        raise UsageError(f"--episodes and --minutes must be >= 0, got {episodes} and {minutes}")
    if cfg.actor.inference == "remote" and cfg.inference.servers < 1:
        raise UsageError(
            "actor.inference=remote needs an inference server and inference.servers is 0: add "
            "--set inference.servers=1 (asrse3 train starts it beside the learner)"
        )
    for check in ROLE_CHECKS.values():
        resolve(check)(cfg, run_dir)


def write_summary(run_dir: RunDir, summary: dict[str, Any]) -> Path:
    """``summary.json`` (this invocation's) and a copy as ``summaries/<n>.json``, n counting the invocations
    of the run folder, so continuing a run never replaces an earlier summary (a ``summary.json`` left by a
    version without ``summaries/`` becomes ``1.json``); ``summary["invocation"]`` is n. Returns the copy."""
    run_dir.summaries.mkdir(parents=True, exist_ok=True)
    kept = sorted(int(p.stem) for p in run_dir.summaries.glob("*.json") if p.stem.isdigit())
    if not kept and run_dir.summary.is_file():
        shutil.copyfile(run_dir.summary, run_dir.summaries / "1.json")
        kept = [1]
    n = (kept[-1] if kept else 0) + 1
    text = json.dumps(summary | {"invocation": n}, indent=1, default=str)
    copy = run_dir.summaries / f"{n}.json"
    copy.write_text(text)
    run_dir.summary.write_text(text)
    return copy


@command("asrse3 train")
def train_main(argv: list[str] | None = None) -> int:
    args = _parse(list(argv or []))
    cfg = _effective_config(args)
    run_dir = RunDir(RunDir.for_config(cfg, args.run_dir).root.resolve())
    check_run(cfg, run_dir, args.episodes, args.minutes)
    hub_port = free_port()
    viewer = prepare_viz(cfg, run_dir.recordings, args.viewer, args.rerun_save)
    prepare_run(cfg, run_dir, hub_port)
    return Supervisor(cfg, run_dir, hub_port, args.episodes, args.minutes, args.json).run(viewer)


class Supervisor:
    """Starts, watches, restarts and stops the roles of one run; its outcome is a ``RunOutcome``."""

    def __init__(
        self,
        cfg: Config,
        run_dir: RunDir,
        hub_port: int,
        episodes: int,
        minutes: float,
        as_json: bool,
    ) -> None:
        self.cfg, self.run_dir, self.hub_port = cfg, run_dir, hub_port
        self.budget_episodes, self.budget_s, self.as_json = episodes, minutes * 60.0, as_json
        self.replay = Role("replay", _role_argv("replay", run_dir), run_dir.log("replay"))
        self.learner = Role("learner", _role_argv("learner", run_dir), run_dir.log("learner"))
        # inference servers for remote-mode actors (docs/inference.md), on the learner's device
        self.inference = [
            Role(
                f"inference-{i}",
                _role_argv("inference", run_dir) + ["--id", str(i)],
                run_dir.log(f"inference-{i}"),
            )
            for i in range(cfg.inference.servers)
        ]
        self.actors = [
            Role(
                f"actor-{i}",
                _role_argv("actor", run_dir) + ["--id", str(i)],
                run_dir.log(f"actor-{i}"),
                nice=ACTOR_NICE,
                actor_id=i,
            )
            for i in range(cfg.actor.count)
        ]
        self.stats = RunStats()
        self.stop = Stop()
        self.evals = GreedyEvals(run_dir, cfg.run.eval_episodes)
        self.clock = PretrainClock()
        self.saw_pretrain = self.evaluated_pretrain = self.warned = False
        self.status_logged = 0.0
        self.shown: tuple[str, int] = ("", 0)  # (learner phase, greedy evaluations) of the last progress line
        # A rerun into the same folder continues the run: the replay restores its log, the learner resumes
        # from its checkpoint, and every actor start takes a new incarnation by the rule actors started
        # without a supervisor follow (common.identity.next_incarnation: Unix time in ms, past the last one
        # of its id in the run folder), so the replay, which keeps the newest incarnation per actor, takes
        # the actors of a folder continued from a cluster run as new ones.
        if run_dir.checkpoint.is_file():
            print(
                f"asrse3 train: continuing the run in {run_dir.root} (use another --run-dir for a new one)",
                file=sys.stderr,
            )

    @property
    def roles(self) -> list[Role]:
        return [self.replay, self.learner, *self.inference, *self.actors]

    def _extra(self, role: Role) -> list[str]:
        if role in self.actors:
            return ["--incarnation", str(role.incarnation)]
        if role is self.learner and self.run_dir.checkpoint.is_file():
            return ["--resume", str(self.run_dir.checkpoint)]
        return []

    def _start(self, role: Role) -> None:
        if role.actor_id is not None:
            role.incarnation = next_incarnation(role.actor_id, self.run_dir.root)
        role.start(self._extra(role))

    def _give_up(self, role: Role, code: int, why: str) -> None:
        """Stop the run because ``role`` cannot go on; its log's last lines say why."""
        tail = "\n".join(f"    {line}" for line in role.log_tail())
        print(f"asrse3 train: {role.name} {why}; the end of {role.log_path}:\n{tail}", file=sys.stderr)
        self.stop.request(RunOutcome.FAILED, f"{role.name} {why} (last exit {code}); see {role.log_path}")

    def _watch(self, role: Role) -> bool:
        """Restart ``role`` if it died; False when it exited cleanly or gave up."""
        code = role.poll()
        if code is None:
            return True
        role.exit_codes.append(code)
        if RunOutcome.from_exit_code(code) is not RunOutcome.FAILED or self.stop.is_set():
            return False
        if code == EXIT_USAGE:  # it refused its input: a restart would refuse it again
            self._give_up(role, code, "refused its configuration")
            return False
        if role.restarts >= MAX_RESTARTS:
            self._give_up(role, code, f"died {role.restarts + 1} times")
            return False
        role.restarts += 1
        cause = (role.log_tail(1) or ["(empty log)"])[0]
        self._start(role)
        print(
            f"asrse3 train: {role.name} exited with {code}: {cause}; restarted (incarnation {role.incarnation})",
            file=sys.stderr,
        )
        return True

    def _check_budget(self, learner_running: bool, actors_running: list[bool], elapsed: float) -> None:
        """Stop with ``FINISHED`` when a budget is spent or the learner / all actors finished their work."""
        episodes = self.stats.snapshot()["episodes"]
        finished = RunOutcome.FINISHED
        if self.budget_episodes and episodes >= self.budget_episodes:
            self.stop.request(finished, f"episode budget reached ({episodes})")
        elif self.budget_s and elapsed >= self.budget_s:
            self.stop.request(finished, f"time budget reached ({elapsed / 60:.1f} min)")
        elif not learner_running and self.learner.exit_codes[-1:] == [0]:
            self.stop.request(finished, "learner finished")
        elif self.actors and not any(actors_running) and all(a.exit_codes[-1:] == [0] for a in self.actors):
            self.stop.request(finished, "actors finished their episodes")

    def _phase(self, learner: dict[str, Any]) -> str:
        """The learner's phase with its ETA at the rate this run measured; starts the greedy evaluation
        after pretraining when the learner reports self-play after a pretraining phase."""
        phase, step = str(learner.get(LearnerStat.PHASE, "-")), int(learner.get(LearnerStat.STEP, 0))
        total = int(learner.get(LearnerStat.PRETRAIN_STEPS, self.cfg.learner.pretrain_steps))
        self.clock.update(phase, step)
        self.saw_pretrain |= phase == "pretrain"
        if phase == "selfplay" and self.saw_pretrain and not self.evaluated_pretrain:
            self.evaluated_pretrain = self.evals.start(AFTER_PRETRAINING, self.stats.snapshot()["episodes"])
        return phase_text(phase, step, total, self.clock.rate)

    def _warn_budget(self, step: int, elapsed: float) -> None:
        """Once the pretraining rate is measured: say so when ``--minutes`` leaves little or no self-play."""
        if self.warned or not self.clock.measured or not self.budget_s:
            return
        self.warned = True
        total = self.cfg.learner.pretrain_steps
        pretrain_s = self.clock.seconds_left(step, total)
        selfplay_s = self.budget_s - elapsed - pretrain_s
        if selfplay_s >= max(0.25 * self.budget_s, 60.0):
            return
        fits = step + int(self.clock.rate * max(self.budget_s - elapsed, 0.0) / 2)
        left = "no self-play" if selfplay_s <= 0 else f"≈ {format_seconds(selfplay_s)} of self-play"
        print(
            f"asrse3 train: warning: the learner pretrains at {self.clock.rate:.2f} steps/s on this machine "
            f"(its first {self.clock.steps_seen} steps), so pretraining ends in ≈ {format_seconds(pretrain_s)} "
            f"and the {self.budget_s / 60:g}-minute budget leaves {left}: give more --minutes, or fewer "
            f"pretraining steps (--set learner.pretrain_steps={fits} takes half of the time left)",
            file=sys.stderr,
        )

    def _log_status(self, fields: dict[str, Any], elapsed: float) -> None:
        """The viewer's status panel (``run/status``), every ``STATUS_SECONDS``, when the run logs to Rerun."""
        viz = self.recorder.viz
        if viz is None or time.monotonic() - self.status_logged < STATUS_SECONDS:
            return
        self.status_logged = time.monotonic()
        phase = str(fields["phase"])
        waiting = (
            " (the actors wait for pretraining to end: their panels fill then)"
            if phase.startswith("pretrain")
            else ""
        )
        left = (
            f"{format_seconds(self.budget_s - elapsed)} of {self.budget_s / 60:g} min left"
            if self.budget_s
            else "no time budget"
        )
        lines = [
            f"**{phase}**{waiting}",
            f"learner step {fields['step']}, weights v{fields['version']}",
            f"self-play episodes {fields['episodes']}, success (last 100) {fields['success']}",
            f"greedy evaluation: {fields.get('greedy', 'none yet')}",
            left,
        ]
        viz.log_status("\n\n".join(lines))

    def _tick(self, progress: Progress, t0: float) -> None:
        self._watch(self.replay)
        learner_running = self._watch(self.learner)
        for server in self.inference:
            self._watch(server)
        actors_running = [self._watch(a) for a in self.actors]
        self.recorder.flush_if_due()
        self.evals.poll()
        elapsed = time.monotonic() - t0
        for left in self.stats.take_left_phases():
            self._show(progress, left, elapsed)
        fields = self._show(progress, self.stats.snapshot()["learner"], elapsed)
        self._log_status(fields, elapsed)
        self._warn_budget(int(fields["step"]), elapsed)
        if not self.stop.is_set():
            self._check_budget(learner_running, actors_running, elapsed)

    def _show(self, progress: Progress, learner: dict[str, Any], elapsed: float) -> dict[str, Any]:
        """The progress line for these learner stats, at once when its phase or greedy evaluations are new;
        returns its fields."""
        snap = self.stats.snapshot()
        fields: dict[str, Any] = {
            "episodes": snap["episodes"],
            "success": round(snap["success_rate_window"], 3) if snap["episodes"] else "–",
            "step": learner.get(LearnerStat.STEP, 0),
            "phase": self._phase(learner),
            "version": learner.get(LearnerStat.VERSION, 0),
        }
        if self.evals.done:
            fields["greedy"] = eval_text(self.evals.done[-1])
        news = (str(learner.get(LearnerStat.PHASE, "-")), len(self.evals.done))  # printed at once
        done = snap["episodes"] if self.budget_episodes else int(elapsed)
        progress.update(done, force=news != self.shown, **fields)
        self.shown = news
        return fields

    def _subscribe_stats(self, hub: zenoh.Session) -> zenoh.Subscriber:
        from common.wire import WireError, decode_stats

        keys = Keys(self.cfg.run.name)

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                st = decode_stats(bytes(sample.payload.to_bytes()))
            except WireError:
                return
            if keys.stats_sender(str(sample.key_expr)) != (st.role, st.ident):
                return  # a payload claiming another role/id than its key (Keys.stats_sender) is forged
            self.stats.on_stats(st.role, st.ident, st.data)
            self.recorder.on_stats(st.role, st.ident, st.time, st.data)

        return hub.declare_subscriber(keys.stats_all, on_sample)

    def run(self, viewer: Viewer | None = None) -> int:
        self.recorder = open_recorder(self.cfg, self.run_dir.root)
        hub = _open_hub(self.cfg, self.hub_port, str(run_secret_path(self.run_dir.root)))
        sub = self._subscribe_stats(hub)
        install_stop_signals(self.stop)
        t0 = time.monotonic()
        total = self.budget_episodes or max(1, int(self.budget_s))
        progress = Progress("train", total, "episodes" if self.budget_episodes else "s", interval=5.0)
        try:
            for role in self.roles:
                self._start(role)
            while not self.stop.wait(0.5):
                self._tick(progress, t0)
        finally:
            self._shutdown()
            self._final_eval()
            sub.undeclare()
            hub.close()
            finish(self.recorder, self.run_dir.root, self.cfg.run.success_window)
            if viewer is not None:
                viewer.close()
        return self._summarise(time.monotonic() - t0)

    def _shutdown(self, grace: float = TEARDOWN_SECONDS + 15.0) -> None:
        """Actors first (they flush their outboxes), then inference servers, the learner (final checkpoint) and
        the replay. ``grace`` outlasts a role's own teardown deadline, so a stuck role writes its stacks to its
        log and exits before it is killed."""
        for group in (self.actors, self.inference, [self.learner], [self.replay]):
            for role in group:
                role.signal(signal.SIGTERM)
            deadline = time.monotonic() + grace
            for role in group:
                while role.poll() is None and time.monotonic() < deadline:
                    time.sleep(0.1)
                if role.poll() is None:
                    print(
                        f"asrse3 train: {role.name} ignored SIGTERM for {grace:.0f}s; killing it",
                        file=sys.stderr,
                    )
                    role.signal(signal.SIGKILL)
                    role.proc.wait()

    def _final_eval(self) -> None:
        """The greedy evaluation of the final checkpoint, unless the run was interrupted or failed (an
        evaluation after pretraining still running gets its bound first)."""
        self.evals.poll(timeout=END_TIMEOUT_S)
        if self.stop.outcome in (RunOutcome.INTERRUPTED, RunOutcome.FAILED) or self.stop.outcome is None:
            self.evals.close()
            return
        if self.evals.start(AT_THE_END, self.stats.snapshot()["episodes"]):
            print("asrse3 train: greedy evaluation of the final checkpoint ...", file=sys.stderr, flush=True)
            if (record := self.evals.poll(timeout=END_TIMEOUT_S)) is not None:
                print(f"asrse3 train: greedy evaluation: {eval_text(record)}", file=sys.stderr)

    def _summary(self, seconds: float) -> dict[str, Any]:
        snap = self.stats.snapshot()
        for role in self.roles:
            if role.proc is not None and len(role.exit_codes) < role.restarts + 1:
                role.exit_codes.append(role.proc.returncode)
        outcome = self.stop.outcome or RunOutcome.STOPPED
        return {
            "run_dir": str(self.run_dir.root),
            "outcome": outcome,
            "stop_reason": self.stop.reason or outcome.value,
            "seconds": round(seconds, 1),
            "episodes": snap["episodes"],
            "success_rate": snap["success_rate"],
            "success_rate_last_100": snap["success_rate_window"],
            "episodes_per_s": snap["episodes"] / seconds if seconds > 0 else 0.0,
            "learner": snap["learner"],
            "replay": snap["replay"],
            "restarts": {r.name: r.restarts for r in self.roles},
            "exit_codes": {r.name: r.exit_codes for r in self.roles},
            "greedy_evals": read_evals(self.run_dir.evals),  # the run's, continued runs included
            **self._episode_curve(),
        }

    def _episode_curve(self) -> dict[str, Any]:
        """The paper's metric from the durable records: success over the last ``run.success_window``
        self-play episodes against episodes (the whole run, continued runs included)."""
        window, path = self.cfg.run.success_window, self.run_dir.episodes
        rows = read_episodes(path) if path.is_file() else None
        curve = success_curve(rows, window) if rows is not None else []
        return {
            "success_window": window,
            "episodes_recorded": curve[-1]["episodes"] if curve else 0,
            "success_rate_last_window": curve[-1]["success_rate"] if curve else 0.0,
            "curve": curve,
        }

    def _summarise(self, seconds: float) -> int:
        """Write ``summary.json``, print the short summary; the exit code is the run outcome's."""
        summary = self._summary(seconds)
        write_summary(self.run_dir, summary)
        print(
            f"asrse3 train: {summary['outcome']}: {summary['stop_reason']}; summary in {self.run_dir.summary}",
            file=sys.stderr,
        )
        if self.as_json:
            short = {
                k: v for k, v in summary.items() if k not in ("curve", "learner", "replay", "greedy_evals")
            }
            print(json.dumps(short, default=str))
        else:
            success = (
                f"success {summary['success_rate']:.3f} (last 100: {summary['success_rate_last_100']:.3f})"
                if summary["episodes"]
                else "success – (no self-play episode yet)"
            )
            print(
                f"episodes {summary['episodes']}  {success}  "
                f"learner step {summary['learner'].get(LearnerStat.STEP, 0)}  {seconds / 60:.1f} min"
            )
        return RunOutcome(summary["outcome"]).exit_code
