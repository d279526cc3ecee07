"""What a new user meets first (issue "A new user's first hour"): one-line errors, no abbreviated options,
summaries kept across continuations, a run that shows its phase, its ETA and greedy evaluations, docs whose
run-folder paths a real run writes, plots with their marks and TensorBoard's internals under ``debug/``.

One real ``asrse3 train`` (replay, learner, one actor, greedy evaluations on, Rerun recorded into the run
folder; about two minutes on two busy cores) is shared by the tests that read a run folder (``short_run``).
"""

from __future__ import annotations

import ast
import glob
import json
import re
import subprocess
import time
from pathlib import Path

import pytest
from conftest import ROOT, run_cli, tiny_config, train_command

from common.cli import COMMANDS, resolve
from common.rundir import RunDir

PRETRAIN_STEPS = 12  # a few: the learner makes ~0.3 steps/s at width 0.125 while other tests share the cores


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory, expert_file: Path) -> tuple[RunDir, str]:
    """A short real run with greedy evaluations: (its run folder, the supervisor's stderr)."""
    run = RunDir(tmp_path_factory.mktemp("first-hour") / "run")
    sets = (
        "run.name=ci-first-hour", "run.eval_episodes=3", f"learner.pretrain_steps={PRETRAIN_STEPS}",
        "learner.batch_size=8", "replay.min_size=8", "learner.target_update=20", "viz.every=4",
    )  # fmt: skip
    budget = ("--episodes", "4", "--minutes", "5")  # self-play episodes; the time only bounds it
    cmd = train_command(run.root, expert_file, "--actors", "1", *budget, "--rerun-save", sets=sets)
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=420)
    assert done.returncode == 0, done.stderr[-3000:]
    return run, done.stderr


# --- errors that agree ---------------------------------------------------------------------------------


def _parser_calls(path: Path) -> list[ast.Call]:
    tree = ast.parse(path.read_text())
    return [
        node
        for node in ast.walk(tree)
        if isinstance(node, ast.Call)
        and getattr(node.func, "attr", getattr(node.func, "id", "")) == "ArgumentParser"
    ]


def test_every_parser_refuses_abbreviated_options():
    """``--minute 1`` once continued a run as ``--minutes 1``: every command's parser has allow_abbrev=False."""
    sources = [
        p for d in ("actor", "common", "learner", "replay", "deploy") for p in (ROOT / d).rglob("*.py")
    ]
    calls = {str(p.relative_to(ROOT)): _parser_calls(p) for p in sources}
    assert sum(map(len, calls.values())) >= 12, "the scan found too few parsers: is it scanning the sources?"
    missing = [
        f"{path}:{c.lineno}"
        for path, found in calls.items()
        for c in found
        if not any(k.arg == "allow_abbrev" and getattr(k.value, "value", None) is False for k in c.keywords)
    ]
    assert not missing, f"ArgumentParser without allow_abbrev=False: {missing}"


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_no_command_takes_an_abbreviation(name, capsys):
    """``--he`` (short for ``--help``) is refused by every ``asrse3`` command instead of printing its help."""
    with pytest.raises(SystemExit) as exit_:
        resolve(COMMANDS[name][0])(["--he"])
    assert exit_.value.code == 2, f"asrse3 {name} took --he as --help"
    assert "usage:" in capsys.readouterr().err


def test_train_refuses_minute_for_minutes():
    done = run_cli("train", "--config", "deploy/configs/default.yaml", "--minute", "1", timeout=60)
    assert done.returncode == 2 and "unrecognized arguments: --minute 1" in done.stderr, done.stderr


def test_remote_inference_without_a_server_is_refused_in_one_line(tmp_path, expert_file):
    done = run_cli(
        "train", "--config", "deploy/configs/default.yaml", "--expert", str(expert_file), "--run-dir",
        str(tmp_path / "run"), "--set", "actor.inference=remote", timeout=120,
    )  # fmt: skip
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert (
        "actor.inference=remote needs an inference server" in lines[0] and "inference.servers=1" in lines[0]
    )


def test_launch_local_prints_a_config_error_as_one_line():
    stamp = ROOT / ".venv" / ".asrse3-installed"
    if not stamp.is_file() or (ROOT / "pyproject.toml").stat().st_mtime > stamp.stat().st_mtime:
        pytest.skip("deploy/setup_env.sh would reinstall .venv first (pyproject.toml is newer); run it once")
    done = subprocess.run(
        ["bash", "deploy/launch_local.sh", "--set", "learner.pretrain_step=10", "--minutes", "0.1"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and "launch_local: task" not in done.stderr, done.stderr
    assert (
        done.stderr.strip()
        .splitlines()[-1]
        .startswith("asrse3 train: unknown config key 'learner.pretrain_step'")
    ), done.stderr


def test_a_continued_run_keeps_every_summary(tmp_path):
    from common.ops.supervisor import write_summary

    run = RunDir(tmp_path / "run").create()
    run.summary.write_text(json.dumps({"episodes": 7}))  # left by a version without summaries/
    write_summary(run, {"episodes": 9})
    write_summary(run, {"episodes": 12})
    kept = {p.name: json.loads(p.read_text()) for p in run.summaries.glob("*.json")}
    assert {k: v["episodes"] for k, v in kept.items()} == {"1.json": 7, "2.json": 9, "3.json": 12}
    assert json.loads(run.summary.read_text()) == kept["3.json"] and kept["3.json"]["invocation"] == 3


# --- a run that shows learning ---------------------------------------------------------------------------


def test_phase_text_and_the_measured_pretraining_rate():
    from common.progress import PretrainClock, phase_text

    assert phase_text("pretrain", 122, 300, 0.0) == "pretrain 122/300, self-play in ≈ ?"
    assert phase_text("pretrain", 122, 300, 0.75) == "pretrain 122/300, self-play in ≈ 3m57s"
    assert phase_text("selfplay", 400, 300, 1.0) == "selfplay"
    clock = PretrainClock(measure_steps=10)
    clock.update("pretrain", 5, now=100.0)  # the first step heard: startup is not counted
    clock.update("pretrain", 10, now=110.0)
    assert not clock.measured and clock.rate == pytest.approx(0.5)
    clock.update("pretrain", 25, now=120.0)
    assert clock.measured and clock.rate == pytest.approx(1.0)
    assert clock.seconds_left(25, 85) == pytest.approx(60.0)


def test_a_budget_that_leaves_little_self_play_is_warned_about(tmp_path, capsys):
    from common.ops.supervisor import Supervisor

    cfg = tiny_config("learner.pretrain_steps=300")
    sup = Supervisor(cfg, RunDir(tmp_path), 0, 0, 10.0, False)  # --minutes 10; no role is started here
    sup.clock.update("pretrain", 2, now=0.0)
    sup._warn_budget(7, elapsed=20.0)
    assert capsys.readouterr().err == "", "warned before the rate was measured"
    sup.clock.update("pretrain", 12, now=20.0)  # 0.5 steps/s: 576 s of pretraining left of 580 s
    sup._warn_budget(12, elapsed=20.0)
    err = capsys.readouterr().err
    assert "warning: the learner pretrains at 0.50 steps/s" in err and "leaves ≈ 4s of self-play" in err, err
    assert "--set learner.pretrain_steps=157" in err
    fast = Supervisor(cfg, RunDir(tmp_path), 0, 0, 10.0, False)
    fast.clock.update("pretrain", 0, now=0.0)
    fast.clock.update("pretrain", 20, now=2.0)  # 10 steps/s: pretraining takes 28 s more
    fast._warn_budget(20, elapsed=10.0)
    assert capsys.readouterr().err == ""


def test_a_pretraining_shorter_than_a_tick_still_gets_its_line(tmp_path, capsys):
    from common.ops.supervisor import RunStats, Supervisor
    from common.progress import Progress

    stats = RunStats()  # what the stats subscriber hears between two ticks of the progress line
    for step, phase in [(0, "pretrain"), (9, "pretrain"), (12, "selfplay"), (13, "selfplay")]:
        stats.on_stats("learner", "0", {"phase": phase, "step": step, "pretrain_steps": 12})
    stats.on_stats("replay", "0", {"phase": "other"})  # only the learner has phases
    left = stats.take_left_phases()
    assert [(d["phase"], d["step"]) for d in left] == [("pretrain", 9)] and stats.take_left_phases() == []
    sup = Supervisor(tiny_config("learner.pretrain_steps=12"), RunDir(tmp_path), 0, 0, 10.0, False)
    sup._show(Progress("train", 10, interval=5.0), left[0], elapsed=3.0)
    assert "phase=pretrain 9/12, self-play in ≈ ?" in capsys.readouterr().err and sup.saw_pretrain


@pytest.mark.slow
def test_short_run_shows_phase_eta_and_greedy_evaluations(short_run):
    run, err = short_run
    progress = [line for line in err.splitlines() if line.startswith("train ")]
    assert any(f"/{PRETRAIN_STEPS}, self-play in ≈ " in line for line in progress), progress
    assert any("success=–" in line for line in progress), "success shown as a number before any episode"
    summary = json.loads(run.summary.read_text())
    evals = summary["greedy_evals"]
    assert [e["label"] for e in evals] == ["after pretraining", "end of run"], evals
    assert evals[0]["step"] == PRETRAIN_STEPS and evals[1]["step"] > PRETRAIN_STEPS
    assert all(e["n"] == 3 and 0 <= e["successes"] <= 3 for e in evals)
    assert any("greedy=" in line for line in progress), "the progress line never showed the evaluation"
    assert summary["invocation"] == 1 and (run.summaries / "1.json").is_file()
    from common.ops.status import render_summary

    assert "greedy:  after pretraining " in render_summary(summary)


# --- docs whose paths a run writes ---------------------------------------------------------------------

ROOTS = r"(?<![\w/<])(?:runs/default|runs/<name>|<run>|<run dir>)/"
PATH = re.compile(ROOTS + r"([A-Za-z0-9_.*<>/-]+)")
METRICS = re.compile(r"`(metrics/[A-Za-z0-9_.*<>-]+)`")


def _doc_paths() -> dict[str, set[str]]:
    """Every run-folder path the docs name (placeholders as globs), with the docs that name it."""
    found: dict[str, set[str]] = {}
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = doc.read_text()
        for m in [*PATH.finditer(text), *METRICS.finditer(text)]:
            path = re.sub(r"<[^>]+>", "*", m.group(1)).rstrip("/.")
            found.setdefault(path, set()).add(doc.name)
    return found


@pytest.mark.slow
def test_every_run_folder_path_the_docs_name_is_written_by_a_run(short_run):
    run, _ = short_run
    paths = _doc_paths()
    assert "learner.ckpt" in paths and "metrics/success.png" in paths, sorted(paths)
    missing = {p: sorted(docs) for p, docs in paths.items() if not glob.glob(str(run.root / p))}
    assert not missing, f"paths the docs name that a run does not write (in {run.root}): {missing}"


# --- plots and TensorBoard --------------------------------------------------------------------------------


@pytest.mark.slow
def test_plots_mark_phase_target_copies_and_evaluations(short_run, tmp_path):
    from common.ops.plot import load_run, plot_losses, plot_success, plot_throughput

    run, _ = short_run
    data = [load_run(run.root)]
    success = plot_success(data, 20, tmp_path / "s.png")
    assert any(label.startswith("greedy evaluation (3 held-out episodes)") for label in success), success
    assert any(label.startswith("self-play starts") for label in success), success
    losses = plot_losses(data, tmp_path / "l.png")
    assert "pretraining ends, self-play starts" in losses and "target-network copy" in losses, losses
    assert plot_throughput(data, tmp_path / "t.png")


def test_rates_are_smoothed():
    import numpy as np

    from common.ops.plot import smooth

    wall = np.arange(0.0, 100.0)
    band = np.where(np.arange(100) % 2 == 0, 0.0, 32.0)  # a sampler that alternates between idle and busy
    out = smooth(wall, band, seconds=30.0)
    assert np.all(np.abs(out[30:] - 16.0) < 1.0) and out[0] == 0.0


def test_tensorboard_puts_internal_counters_under_debug(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from common.ops.metrics import MetricsRecorder

    rec = MetricsRecorder(tmp_path)
    rec.on_stats("learner", "0", time.time(), {"step": 3, "loss": 0.5, "loss_td": {"q1": 0.2}, "td_error": 0.1,
                                               "paused": False, "replay_retries": 2, "steps_per_s": 1.5})  # fmt: skip
    rec.on_stats("replay", "0", time.time(), {"samples_per_insert": 6.2, "sizes": {"expert": 10},
                                              "log_torn": {"expert": 0}, "spi_band": [5.9, 6.9]})  # fmt: skip
    rec.on_stats("actor", "0", time.time(), {"success": True, "length": 2, "policy_version": 1})
    rec.close()
    acc = EventAccumulator(str(tmp_path), size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    first_page = {t for t in tags if not t.startswith("debug/")}
    assert first_page == {
        "learner/loss", "learner/loss_td/q1", "learner/td_error", "learner/steps_per_s", "replay/samples_per_insert",
        "replay/sizes/expert", "actor/success", "actor/length", "actor/success_rate",
    }, first_page  # fmt: skip
    assert {"debug/learner/paused", "debug/replay/log_torn/expert", "debug/replay/spi_band/0"} <= tags
