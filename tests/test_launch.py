"""The expert dataset a run trains on is the run's own: ``launch_local.sh`` names and makes it from the
effective config (YAML + ``--set``), and the replay refuses a dataset of another task, action space or image
size with one line."""

import json
import subprocess

import pytest
from conftest import ROOT, run_cli

from common.dataset import scan_dataset
from common.rundir import RunDir


@pytest.mark.parametrize(
    "override,needs",
    [
        ("env.task=4s", "task is '2s', this run needs '4s'"),
        ("env.action_space=6dof", "action_space is 'xyt'"),
    ],
)
def test_replay_refuses_a_mismatched_dataset_with_one_line(tmp_path, expert_file, override, needs):
    """``expert_file`` is a 2s x-y-θ dataset (conftest)."""
    done = run_cli(
        "replay", "--expert", str(expert_file), "--set", override, "--set", f"replay.storage_dir={tmp_path / 'r'}",
        timeout=120,
    )  # fmt: skip
    assert done.returncode != 0
    lines = [line for line in done.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and needs in lines[0] and "Traceback" not in done.stderr, done.stderr[-2000:]


@pytest.mark.slow
def test_launch_local_makes_and_trains_on_the_overridden_tasks_dataset(tmp_path):
    stamp = ROOT / ".venv" / ".asrse3-installed"
    if not stamp.is_file() or (ROOT / "pyproject.toml").stat().st_mtime > stamp.stat().st_mtime:
        pytest.skip("deploy/setup_env.sh would reinstall .venv first (pyproject.toml is newer); run it once")
    dataset = ROOT / "data" / "4s-xyt-12.expert"
    dataset.unlink(missing_ok=True)
    run_dir = tmp_path / "run"
    cmd = [
        "bash", str(ROOT / "deploy/launch_local.sh"), "--set", "env.task=4s", "--transitions", "12",
        "--minutes", "0.3", "--actors", "1", "--run-dir", str(run_dir), "--json", "--set", "run.name=ci-launch",
        "--set", "model.width=0.125", "--set", "learner.pretrain_steps=4", "--set=learner.batch_size=8",
        "--set", "replay.min_size=8",
    ]  # fmt: skip
    try:
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=400)
        assert done.returncode == 0, done.stderr[-3000:]
        assert "task 4s, action space xyt: expert dataset data/4s-xyt-12.expert" in done.stderr
        assert scan_dataset(dataset).header["task"] == "4s"
        config = RunDir(run_dir).config.read_text()
        assert "task: 4s" in config and str(dataset) in config
        assert json.loads(done.stdout.strip().splitlines()[-1])["stop_reason"].startswith("time budget")
    finally:
        dataset.unlink(missing_ok=True)
