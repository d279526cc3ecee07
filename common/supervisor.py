"""``asrse3 train``: replay, learner and N actors on this host as supervised subprocesses (docs/design.md §1, §9).

The supervisor writes the resolved config into the run folder, starts every role with the same CLI the
cluster uses, and holds the Zenoh session the one-host peers meet through (they connect to its loopback
endpoint and find each other by gossip). It restarts a role that dies — an actor with a new incarnation, the
replay (which restores from its segment log), the learner with ``--resume`` from its latest checkpoint —,
stops everything when the budget (episodes or minutes) is spent or on Ctrl-C, and leaves ``summary.json``
with the success curve next to the logs and checkpoints.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from common.config import Config, load_config
from common.keys import Keys
from common.progress import Progress

MAX_RESTARTS = 5
# On one host the actors yield the CPU to the learner: with few cores, full-speed actors would starve it.
ACTOR_NICE = 10
VIEWER_GRPC = "rerun+http://127.0.0.1:9876/proxy"


_LIBC = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
_PR_SET_PDEATHSIG = 1


def _die_with_supervisor() -> None:
    """In the child before exec: SIGTERM when the supervisor dies, even by SIGKILL (Linux prctl)."""
    _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Role:
    """One supervised process: its command line, log file and restart history."""

    name: str  # "replay", "learner", "actor-3"
    argv: list[str]
    log_path: Path
    nice: int = 0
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


class RunStats:
    """What the supervisor hears on ``stats/**``: episode results and the latest learner/replay stats."""

    def __init__(self, window: int = 100) -> None:
        self.lock = threading.Lock()
        self.episodes = 0
        self.successes = 0
        self.recent: deque[float] = deque(maxlen=window)
        self.curve: list[dict[str, float]] = []
        self.latest: dict[str, dict[str, Any]] = {}
        self.t0 = time.monotonic()

    def on_stats(self, role: str, ident: str, data: dict[str, Any]) -> None:
        with self.lock:
            self.latest[f"{role}/{ident}"] = data
            if role == "actor" and "success" in data:
                self.episodes += 1
                self.successes += int(bool(data["success"]))
                self.recent.append(float(bool(data["success"])))
                self.curve.append(
                    {
                        "wall_s": round(time.monotonic() - self.t0, 2),
                        "episodes": self.episodes,
                        "success_rate_window": sum(self.recent) / len(self.recent),
                        "policy_version": data.get("policy_version", -1),
                    }
                )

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
                "curve": list(self.curve),
            }


def _role_argv(command: str, config_path: Path, run_dir: Path | None = None) -> list[str]:
    where = ["--run-dir", str(run_dir)] if run_dir is not None else []
    return [sys.executable, "-m", "common.cli", command, "--config", str(config_path), *where]


def _latest_checkpoint(run_dir: Path) -> Path | None:
    """The learner's checkpoint (``learner.service`` writes ``<run dir>/learner.ckpt`` atomically)."""
    ckpt = run_dir / "learner.ckpt"
    return ckpt if ckpt.is_file() else None


def _open_hub(cfg: Config, port: int):  # noqa: ANN202 - zenoh.Session
    from common.config import TransportConfig
    from common.transport import open_session

    t = cfg.transport
    return open_session(
        TransportConfig(
            mode="peer",
            listen=[f"tcp/127.0.0.1:{port}"],
            shared_memory=t.shared_memory,
            shm_pool_mb=t.shm_pool_mb,
        )
    )


def prepare_run(cfg: Config, run_dir: Path, hub_port: int) -> Path:
    """Write the config every role reads: this run's, with transport pointed at the supervisor's hub."""
    run_dir.mkdir(parents=True, exist_ok=True)
    data = cfg.to_dict()
    data["transport"]["mode"] = "peer"
    data["transport"]["connect"] = [f"tcp/127.0.0.1:{hub_port}"]
    data["transport"]["listen"] = []
    data["replay"]["storage_dir"] = data["replay"]["storage_dir"] or str(run_dir / "replay")
    path = run_dir / "config.yaml"
    path.write_text(yaml.safe_dump(json.loads(json.dumps(data)), sort_keys=False))
    (run_dir / "zenoh_endpoint").write_text(f"tcp/127.0.0.1:{hub_port}\n")
    return path


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="asrse3 train", description="run replay, learner and actors on this host"
    )
    p.add_argument("--config", required=True, help="run config YAML (deploy/configs/*.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    p.add_argument("--actors", type=int, help="number of actor processes (actor.count)")
    p.add_argument("--episodes", type=int, default=0, help="stop after this many self-play episodes in total")
    p.add_argument("--minutes", type=float, default=0.0, help="stop after this much wall time")
    p.add_argument("--run-dir", help="run folder (default <run.out_dir>/<run.name>)")
    p.add_argument("--expert", help="expert dataset file for the replay (replay.expert_path)")
    p.add_argument("--viewer", action="store_true", help="spawn a Rerun viewer and stream to it")
    p.add_argument("--rerun-save", metavar="RRD", help="record Rerun data to .rrd files instead of a viewer")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line at the end")
    return p.parse_args(argv)


def train_main(argv: list[str] | None = None) -> int:
    args = _parse(list(argv or []))
    overrides = list(args.set)
    if args.actors is not None:
        overrides.append(f"actor.count={args.actors}")
    if args.expert:
        overrides.append(f"replay.expert_path={Path(args.expert).resolve()}")
    if args.viewer:
        overrides += ["viz.enabled=true", f"viz.connect={VIEWER_GRPC}"]
    elif args.rerun_save:
        overrides += ["viz.enabled=true", f"viz.save={Path(args.rerun_save).resolve()}"]
    cfg = load_config(args.config, overrides)
    if cfg.replay.expert_path and not Path(cfg.replay.expert_path).is_file():
        raise SystemExit(
            f"asrse3 train: expert dataset '{cfg.replay.expert_path}' does not exist; make it with "
            f"`asrse3 expert --task {cfg.env.task} --action-space {cfg.env.action_space} --out FILE`"
        )
    run_dir = Path(args.run_dir or Path(cfg.run.out_dir) / cfg.run.name).resolve()
    hub_port = free_port()
    config_path = prepare_run(cfg, run_dir, hub_port)
    viewer = None
    if args.viewer:
        rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
        viewer = subprocess.Popen([rerun], stdin=subprocess.DEVNULL, start_new_session=True)
    return Supervisor(cfg, run_dir, config_path, hub_port, args.episodes, args.minutes, args.json).run(viewer)


class Supervisor:
    """Starts, watches, restarts and stops the roles of one run."""

    def __init__(
        self,
        cfg: Config,
        run_dir: Path,
        config_path: Path,
        hub_port: int,
        episodes: int,
        minutes: float,
        as_json: bool,
    ) -> None:
        self.cfg, self.run_dir, self.hub_port = cfg, run_dir, hub_port
        self.budget_episodes, self.budget_s, self.as_json = episodes, minutes * 60.0, as_json
        logs = run_dir / "logs"
        self.replay = Role("replay", _role_argv("replay", config_path), logs / "replay.log")
        self.learner = Role("learner", _role_argv("learner", config_path, run_dir), logs / "learner.log")
        self.actors = [
            Role(
                f"actor-{i}",
                _role_argv("actor", config_path, run_dir) + ["--id", str(i)],
                logs / f"actor-{i}.log",
                nice=ACTOR_NICE,
            )
            for i in range(cfg.actor.count)
        ]
        self.stats = RunStats()
        self.stop = threading.Event()
        self.reason = ""
        # A rerun into the same folder continues the run: the replay restores its log, the learner resumes
        # from its checkpoint, and every actor starts past its last incarnation (the replay ignores
        # transitions of an (actor, incarnation, seq) it already holds, so reusing one would lose data).
        self.incarnations_path = run_dir / "incarnations.json"
        path = self.incarnations_path
        self.incarnations: dict[str, int] = json.loads(path.read_text()) if path.is_file() else {}
        for role in self.actors:
            if role.name in self.incarnations:
                role.incarnation = int(self.incarnations[role.name]) + 1
        if _latest_checkpoint(run_dir) is not None:
            print(
                f"asrse3 train: continuing the run in {run_dir} (use another --run-dir for a new one)",
                file=sys.stderr,
            )

    def _extra(self, role: Role) -> list[str]:
        if role.name.startswith("actor"):
            return ["--incarnation", str(role.incarnation)]
        if role is self.learner and (ckpt := _latest_checkpoint(self.run_dir)):
            return ["--resume", str(ckpt)]
        return []

    def _start(self, role: Role) -> None:
        role.start(self._extra(role))
        if role in self.actors:
            self.incarnations[role.name] = role.incarnation
            tmp = self.incarnations_path.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.incarnations))
            os.replace(tmp, self.incarnations_path)

    def _watch(self, role: Role) -> bool:
        """Restart ``role`` if it died; False when it exited cleanly or gave up."""
        code = role.poll()
        if code is None:
            return True
        role.exit_codes.append(code)
        if code == 0 or self.stop.is_set():
            return False
        if role.restarts >= MAX_RESTARTS:
            self.reason = (
                f"{role.name} died {role.restarts + 1} times (last exit {code}); see {role.log_path}"
            )
            self.stop.set()
            return False
        role.restarts += 1
        role.incarnation += 1
        print(
            f"asrse3 train: {role.name} exited with {code}; restarting (incarnation {role.incarnation})",
            file=sys.stderr,
        )
        self._start(role)
        return True

    def run(self, viewer: subprocess.Popen | None = None) -> int:
        from common.wire import WireError, decode_stats

        hub = _open_hub(self.cfg, self.hub_port)
        keys = Keys(self.cfg.run.name)

        def on_sample(sample: Any) -> None:
            try:
                st = decode_stats(bytes(sample.payload.to_bytes()))
            except WireError:
                return
            self.stats.on_stats(st.role, st.ident, st.data)

        sub = hub.declare_subscriber(keys.stats_all, on_sample)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(
                sig, lambda *_: (setattr(self, "reason", self.reason or "interrupted"), self.stop.set())
            )
        t0 = time.monotonic()
        total = self.budget_episodes or max(1, int(self.budget_s))
        progress = Progress("train", total, "episodes" if self.budget_episodes else "s", interval=5.0)
        self._start(self.replay)
        self._start(self.learner)
        for actor in self.actors:
            self._start(actor)
        try:
            while not self.stop.wait(0.5):
                self._watch(self.replay)
                learner_running = self._watch(self.learner)
                actors_running = [self._watch(a) for a in self.actors]
                snap = self.stats.snapshot()
                elapsed = time.monotonic() - t0
                learner = snap["learner"]
                progress.update(
                    snap["episodes"] if self.budget_episodes else int(elapsed),
                    episodes=snap["episodes"],
                    success=round(snap["success_rate_window"], 3),
                    step=learner.get("step", 0),
                    phase=learner.get("phase", "-"),
                    version=learner.get("version", 0),
                )
                if self.budget_episodes and snap["episodes"] >= self.budget_episodes:
                    self.reason = f"episode budget reached ({snap['episodes']})"
                elif self.budget_s and elapsed >= self.budget_s:
                    self.reason = f"time budget reached ({elapsed / 60:.1f} min)"
                elif not learner_running and self.learner.exit_codes and self.learner.exit_codes[-1] == 0:
                    self.reason = "learner finished"
                elif (
                    self.actors
                    and not any(actors_running)
                    and all(a.exit_codes[-1:] == [0] for a in self.actors)
                ):
                    self.reason = "actors finished their episodes"
                if self.reason:
                    self.stop.set()
        finally:
            self._shutdown()
            sub.undeclare()
            hub.close()
            if viewer is not None:
                print("asrse3 train: the Rerun viewer stays open; close it when done", file=sys.stderr)
        return self._summarise(time.monotonic() - t0)

    def _shutdown(self, grace: float = 30.0) -> None:
        """Actors first (they flush their outboxes), then the learner (final checkpoint), then the replay."""
        for group in (self.actors, [self.learner], [self.replay]):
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

    def _summarise(self, seconds: float) -> int:
        snap = self.stats.snapshot()
        roles = [self.replay, self.learner, *self.actors]
        for role in roles:
            if role.proc is not None and len(role.exit_codes) < role.restarts + 1:
                role.exit_codes.append(role.proc.returncode)
        summary = {
            "run_dir": str(self.run_dir),
            "stop_reason": self.reason or "stopped",
            "seconds": round(seconds, 1),
            "episodes": snap["episodes"],
            "success_rate": snap["success_rate"],
            "success_rate_last_100": snap["success_rate_window"],
            "episodes_per_s": snap["episodes"] / seconds if seconds > 0 else 0.0,
            "learner": snap["learner"],
            "replay": snap["replay"],
            "restarts": {r.name: r.restarts for r in roles},
            "exit_codes": {r.name: r.exit_codes for r in roles},
            "curve": snap["curve"],
        }
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
        failed = self.reason.startswith(tuple(r.name for r in roles)) and "died" in self.reason
        short = {k: v for k, v in summary.items() if k not in ("curve", "learner", "replay")}
        print(
            f"asrse3 train: {summary['stop_reason']}; summary in {self.run_dir / 'summary.json'}",
            file=sys.stderr,
        )
        if self.as_json:
            print(json.dumps(short, default=str))
        else:
            print(
                f"episodes {snap['episodes']}  success {snap['success_rate']:.3f} "
                f"(last 100: {snap['success_rate_window']:.3f})  learner step {snap['learner'].get('step', 0)}  "
                f"{seconds / 60:.1f} min"
            )
        return 1 if failed or not math.isfinite(seconds) else 0
