"""Mistakes a user makes get one line on stderr and a non-zero exit, before any role starts.

Each case runs the real ``asrse3`` command in a subprocess: unknown ``--set`` keys, YAML and path mistakes,
an actor count below 1, an unknown task, pretraining without an expert dataset, continuing a run with another
model, ``pretrain`` over an existing checkpoint; a role that refuses its configuration makes ``train`` print
the end of its log; ``--version``; ``status`` on a finished run reads its ``summary.json``.
"""

from __future__ import annotations

import json
import signal
import time

import pytest
import torch
from conftest import ROOT, run_cli, start_cli, tiny_config

from common.ops.supervisor import prepare_run
from common.rundir import RunDir
from common.transport import free_port

DEFAULT = str(ROOT / "deploy/configs/default.yaml")


def _one_line_error(proc, *needles: str) -> str:
    """The command failed with exit 2 and exactly one line on stderr naming each of ``needles``."""
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1, proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def test_version():
    proc = run_cli("--version")
    assert proc.returncode == 0 and proc.stdout.startswith("asrse3 ")


@pytest.mark.parametrize("command", ["replay", "train", "learner", "actor", "status"])
def test_unknown_set_key_is_one_line(command, tmp_path):
    extra = {"train": ["--config", DEFAULT], "actor": ["--id", "0"], "status": ["--config", DEFAULT]}
    proc = run_cli(command, *extra.get(command, []), "--set", "replay.min_sise=3", timeout=60)
    _one_line_error(proc, f"asrse3 {command}:", "replay.min_sise")


def test_yaml_and_path_mistakes_are_one_line(tmp_path):
    broken = tmp_path / "broken.yaml"
    broken.write_text("replay: {min_size: [\n")
    _one_line_error(run_cli("learner", "--config", str(broken)), "not valid YAML", str(broken))
    _one_line_error(run_cli("train", "--config", str(tmp_path / "nope.yaml")), "does not exist")
    _one_line_error(run_cli("replay", "--set", "replay.min_size=["), "replay.min_size", "not valid YAML")
    _one_line_error(run_cli("status", "--run-dir", str(tmp_path)), "is it a run folder")


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--actors", "0"], ["actor.count must be at least 1", "got 0"]),
        (["--actors", "-1"], ["actor.count must be at least 1", "got -1"]),
        (["--set", "env.task=9z", "--set", "learner.pretrain_steps=0"], ["env.task", "unknown task '9z'"]),
        ([], ["learner.pretrain_steps is 100", "--expert"]),
        (["--expert", "/nonexistent/2s.expert", "--set", "learner.pretrain_steps=0"], ["does not exist"]),
        pytest.param(
            ["--set", "learner.device=cuda", "--set", "learner.pretrain_steps=0"],
            ["learner.device is 'cuda' but no CUDA device"],
            marks=pytest.mark.skipif(torch.cuda.is_available(), reason="this host has a CUDA device"),
        ),
    ],
)
def test_train_refuses_a_bad_run_before_starting_any_role(tmp_path, args, needles):
    run_dir = tmp_path / "run"
    proc = run_cli("train", "--config", DEFAULT, "--run-dir", str(run_dir), "--minutes", "0.1", *args)
    _one_line_error(proc, "asrse3 train:", *needles)
    assert not run_dir.exists(), "a role was started (the run folder exists)"


def test_an_endpoint_zenoh_refuses_is_one_line(port, tmp_path):
    from common.config import TransportConfig
    from common.transport import open_session

    busy = open_session(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    try:
        listen = ["--set", f'transport.listen=["tcp/127.0.0.1:{port}"]']
        proc = run_cli("replay", "--run-dir", str(tmp_path / "run"), *listen, timeout=60)
    finally:
        busy.close()
    _one_line_error(proc, "asrse3 replay: cannot open a zenoh peer session", str(port), "transport.listen")


def test_a_run_folder_that_cannot_be_made_is_one_line(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    args = ["--run-dir", str(blocker / "run"), "--set", "learner.pretrain_steps=0"]
    _one_line_error(run_cli("train", "--config", DEFAULT, *args), "cannot use", "as the run folder")


def test_continuing_a_run_with_another_model_is_refused(tmp_path):
    from learner.agent import Agent
    from learner.checkpoint import save_checkpoint

    run_dir = RunDir(tmp_path / "run").create()
    cfg = tiny_config()
    save_checkpoint(run_dir.checkpoint, cfg, Agent(cfg).state_dict(), {"step": 3})
    args = [
        "--run-dir",
        str(run_dir.root),
        "--set",
        "learner.pretrain_steps=0",
        "--set",
        "learner.device=cpu",
    ]
    proc = run_cli("train", "--config", DEFAULT, *args, "--set", "model.width=0.25")
    _one_line_error(proc, "cannot continue the run", str(run_dir.root), "arch")
    assert not run_dir.logs.exists()


def test_pretrain_refuses_to_overwrite_a_checkpoint(tmp_path):
    out = tmp_path / "model.ckpt"
    out.write_bytes(b"an earlier run's checkpoint")
    args = ["--expert", str(tmp_path / "2s.expert"), "--steps", "1", "--out", str(out)]
    _one_line_error(run_cli("pretrain", *args), "exists", "--resume", "--force")
    assert out.read_bytes() == b"an earlier run's checkpoint"
    # --force goes past the check (and then fails on the missing dataset, also in one line)
    _one_line_error(run_cli("pretrain", *args, "--force"), "2s.expert")


def test_status_on_a_finished_run_reads_its_summary(tmp_path):
    run_dir = RunDir(tmp_path / "run")
    prepare_run(tiny_config("run.name=done"), run_dir, free_port())
    summary = {
        "run_dir": str(run_dir.root),
        "outcome": "finished",
        "stop_reason": "episode budget reached (7)",
    }
    summary |= {"seconds": 60.0, "episodes": 7, "success_rate": 0.25, "learner": {"step": 42}}
    run_dir.summary.write_text(json.dumps(summary))
    proc = run_cli("status", "--run-dir", str(run_dir.root), "--seconds", "0.2")
    assert proc.returncode == 0, proc.stderr
    assert (
        "finished" in proc.stdout and "episode budget reached (7)" in proc.stdout and "step 42" in proc.stdout
    )
    as_json = run_cli("status", "--run-dir", str(run_dir.root), "--seconds", "0.2", "--json")
    picture = json.loads(as_json.stdout)
    assert picture["alive"] == [] and picture["summary"]["episodes"] == 7


def test_a_role_that_refuses_its_config_stops_train_with_its_log_tail(tmp_path):
    """The actor cannot build its outbox (``actor.outbox_size=0``): exit 2, no restart loop, the cause on the
    console, ``train`` fails with the outcome ``failed``."""
    run_dir = tmp_path / "run"
    args = ["--config", DEFAULT, "--run-dir", str(run_dir), "--actors", "1", "--minutes", "2", "--json"]
    args += [
        "--set",
        "learner.pretrain_steps=0",
        "--set",
        "model.width=0.125",
        "--set",
        "actor.outbox_size=0",
    ]
    proc = run_cli("train", *args, "--set", "run.name=refuse", timeout=180)
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "actor-0 refused its configuration" in proc.stderr
    assert "asrse3 actor: actor.outbox_size must be >= 1, got 0" in proc.stderr  # the log's last lines
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["outcome"] == "failed" and summary["restarts"]["actor-0"] == 0


def test_ctrl_c_on_train_exits_130(tmp_path):
    run_dir = RunDir(tmp_path / "run")
    args = ["--config", DEFAULT, "--run-dir", str(run_dir.root), "--actors", "1", "--minutes", "2"]
    args += ["--set", "learner.pretrain_steps=0", "--set", "model.width=0.125", "--set", "run.name=ctrlc"]
    proc = start_cli("train", *args, cwd=ROOT)
    try:
        deadline = time.monotonic() + 60
        while not run_dir.log("actor-0").is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-3000:]
    assert json.loads(run_dir.summary.read_text())["outcome"] == "interrupted"
