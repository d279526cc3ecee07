"""`asrse3 train` end to end on loopback: real replay, learner and actor processes under the supervisor.

One bounded run checks what a user relies on: episodes arrive and are counted, the learner trains and its
weight versions reach the actors, an actor killed with SIGKILL comes back with a new incarnation, and the
budget stops everything cleanly with a summary and a checkpoint in the run folder.
"""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from conftest import ROOT, tiny_config, train_command

from common.config import load_config
from common.keys import Keys
from common.ops.supervisor import _open_hub, prepare_run
from common.rundir import RunDir
from common.security import run_secret_path
from common.transport import free_port, open_session

START = re.compile(r"=== start actor-\d+ incarnation (\d+) ")  # the supervisor's line at each start


def _role_args(run_dir: Path) -> dict[int, list[str]]:
    """Command lines of the processes started for the run in ``run_dir`` (they all read its config.yaml)."""
    found = {}
    for proc in Path("/proc").iterdir():
        try:
            args = (proc / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if proc.name.isdigit() and str(RunDir(run_dir).config) in args:
            found[int(proc.name)] = args
    return found


def _role_pids(run_dir: Path) -> list[int]:
    return list(_role_args(run_dir))


def _actor_pids(run_dir: Path, actor_id: int) -> list[int]:
    return [
        pid
        for pid, args in _role_args(run_dir).items()
        if "actor" in args and "--id" in args and args[args.index("--id") + 1] == str(actor_id)
    ]


def test_train_runs_restarts_an_actor_and_stops_on_budget(tmp_path, expert_file):
    run_dir = tmp_path / "run"
    sets = (
        "run.name=ci-train",
        "learner.pretrain_steps=6",
        "learner.weights_every=2",
        "learner.target_update=4",
        "learner.batch_size=8",
        "replay.min_size=8",
    )
    # an episode budget (self-play starts only after pretraining, however long the roles take to start on a
    # busy machine); the time budget is only a bound here (test_launch and test_slurm stop on one)
    budget = ("--episodes", "10", "--minutes", "6")
    cmd = train_command(run_dir, expert_file, "--actors", "2", *budget, "--json", sets=sets)
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline, picture = time.monotonic() + 90, {"alive": []}
        want = {"replay/0", "learner/0", "actor/0", "actor/1"}
        while time.monotonic() < deadline and not want <= set(picture["alive"]):
            if not RunDir(run_dir).config.is_file():
                time.sleep(0.5)
                continue
            status = subprocess.run(
                [sys.executable, "-m", "common.cli", "status", "--run-dir", str(run_dir), "--seconds", "3", "--json"],
                cwd=ROOT, capture_output=True, text=True, timeout=60,
            )  # fmt: skip
            assert status.returncode == 0, status.stderr
            picture = json.loads(status.stdout)
        assert want <= set(picture["alive"]), f"roles alive: {picture['alive']}"
        pids = _actor_pids(run_dir, 1)
        assert pids, "no process of actor 1 found"
        for pid in pids:
            os.kill(pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=420)
    finally:
        if proc.poll() is None:  # a failed assertion: SIGKILL the supervisor, its roles must follow
            proc.kill()
            proc.wait()
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and (_actor_pids(run_dir, 0) or _actor_pids(run_dir, 1)):
                time.sleep(0.5)
    assert proc.returncode == 0, err[-3000:]
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["stop_reason"].startswith("episode budget") and summary["episodes"] >= 10, summary
    assert summary["restarts"]["actor-1"] >= 1 and summary["restarts"]["learner"] == 0
    full = json.loads(RunDir(run_dir).summary.read_text())
    assert full["learner"].get("step", 0) > 0, "the learner never reported a training step"
    versions = [c["policy_version"] for c in full["curve"]]
    assert max(versions) > min(versions), "actors never acted with newer weights"
    starts = START.findall(RunDir(run_dir).log("actor-1").read_text())
    assert len(starts) >= 2 and starts == sorted(set(starts), key=int), f"actor-1's incarnations: {starts}"
    assert RunDir(run_dir).checkpoint.is_file(), "no checkpoint in the run folder"
    assert not _actor_pids(run_dir, 0) and not _actor_pids(run_dir, 1), "actors left running"


def test_roles_die_with_a_killed_supervisor(tmp_path, expert_file):
    run_dir = tmp_path / "run"
    cmd = train_command(
        run_dir, expert_file, "--actors", "1", "--minutes", "5", sets=("run.name=ci-orphans",)
    )
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(_role_pids(run_dir)) < 3:
        time.sleep(0.5)
    assert len(_role_pids(run_dir)) == 3, "replay, learner and the actor did not all start"
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 45
    while time.monotonic() < deadline and _role_pids(run_dir):
        time.sleep(0.5)
    left = _role_pids(run_dir)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, "roles outlived their supervisor"


def test_rerun_in_the_same_folder_continues_the_run(tmp_path, expert_file):
    run_dir = tmp_path / "run"
    # self-play starts after pretraining (a short one here), and each run stops after 3 self-play episodes, so
    # both runs add self-play data however slowly the roles start on a busy machine
    sets = (
        "run.name=ci-rerun",
        "learner.batch_size=8",
        "learner.checkpoint_seconds=5",
        "learner.pretrain_steps=6",
    )
    cmd = train_command(
        run_dir, expert_file, "--actors", "1", "--episodes", "3", "--minutes", "3", "--json", sets=sets
    )
    started_ms = int(time.time() * 1000)
    first = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert first.returncode == 0, first.stderr[-3000:]
    before = json.loads(RunDir(run_dir).summary.read_text())
    second = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert second.returncode == 0, second.stderr[-3000:]
    after = json.loads(RunDir(run_dir).summary.read_text())
    assert "continuing the run" in second.stderr
    # the replay restored the first run's table and stored the second run's transitions next to them
    assert after["replay"]["sizes"]["selfplay"] > before["replay"]["sizes"]["selfplay"] > 0
    assert after["replay"]["duplicates"] == 0
    # each run's actor was a new incarnation by the rule of actors started without the supervisor (Unix
    # time in ms, past the last one of its id in the run folder: common.identity), the last one recorded
    incarnations = sorted(int(p.name.split(".")[1]) for p in RunDir(run_dir).actors.glob("actor-0.*.json"))
    assert len(incarnations) == 2 and incarnations[0] >= started_ms, incarnations
    assert RunDir(run_dir).actor_incarnation(0).read_text().strip() == str(incarnations[1])
    assert after["learner"]["step"] > before["learner"]["step"]


def test_every_role_of_a_one_host_run_is_a_client_of_its_hub(tmp_path):
    """The run config `asrse3 train` writes makes each role a client of the supervisor's router, so any two
    roles reach each other through it. (As peers meeting by gossip, a continued run once came up without the
    actor-learner link: the actor waited for weights for good, both still linked to the hub.)"""
    run_dir, port = RunDir(tmp_path / "run"), free_port()
    prepare_run(tiny_config("run.name=ci-hub"), run_dir, port)
    transport = load_config(run_dir.config).transport
    assert (
        transport.mode == "client"
        and transport.listen == []
        and transport.connect == [f"tcp/127.0.0.1:{port}"]
    )
    hub = _open_hub(load_config(run_dir.config), port, str(run_secret_path(run_dir.root)))
    learner, actor = open_session(transport), open_session(transport)
    try:
        got: list[bytes] = []
        sub = actor.declare_subscriber(
            Keys("ci-hub").weights, lambda s: got.append(bytes(s.payload.to_bytes()))
        )
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:
            learner.put(Keys("ci-hub").weights, b"v1")
            time.sleep(0.1)
        sub.undeclare()
        assert got and got[0] == b"v1", "a message from one role did not reach another through the hub"
        for role in (learner, actor):
            assert list(role.info.routers_zid()) == [hub.info.zid()] and not list(role.info.peers_zid())
    finally:
        actor.close()
        learner.close()
        hub.close()
