"""Pretraining first, then self-play (paper Algorithm 1): a real ``asrse3 train`` run on loopback.

- with a small ``learner.pretrain_steps``, no self-play transition, episode record or curve point exists
  from before the learner's first ``selfplay`` weights, and the durable episode records hold every counted
  episode; continuing the run appends to them (no rewrite, no duplicate across the actor's restart) and the
  moving-average curve in ``summary.json`` is computed from all of them;
- ``learner.pretrain_steps: 0`` goes straight to self-play: the first weights (version 1, step 0) are
  ``selfplay`` weights.
"""

import json
import re
import subprocess

import numpy as np
import pytest
from conftest import ROOT, train_command

from common.config import load_config
from common.episodes import moving_average, read_episodes
from common.rundir import RunDir
from common.wire import WireSpec, decode_transition
from replay.segment_log import SegmentLog


def test_progress_and_status_show_the_phase_and_the_limiter():
    from common.ops.status import render
    from common.statkeys import learner_phase

    assert learner_phase({"phase": "pretrain", "step": 120, "pretrain_steps": 300}) == "pretrain 120/300"
    assert learner_phase({"phase": "selfplay", "step": 400, "pretrain_steps": 300}) == "selfplay"
    assert learner_phase({}) == "-"
    picture = {
        "alive": ["actor/0", "learner/0", "replay/0"],
        "episodes": [],
        "latest": {
            "learner/0": {"step": 120, "phase": "pretrain", "pretrain_steps": 300, "version": 5},
            "actor/0": {"waiting": "pretrain", "learner_step": 100},
            "replay/0": {
                "sizes": {"expert": 64, "selfplay": 0},
                "samples_per_insert": 6.1,
                "spi_band": [5.9, 6.9],
                "flow": "hold",
                "learner_wait_s": 3.0,
                "actor_hold_s": 12.0,
                "episodes": 7,
            },
        },
    }
    text = render(picture)
    assert "phase pretrain 120/300" in text
    assert "waiting for the learner's self-play weights: 0" in text
    assert "samples/insert 6.10 (band 5.90-6.90)  actors hold" in text and "actors held 12 s" in text


FIRST_SELFPLAY = re.compile(r"first self-play weights: version (\d+) at step (\d+)")


def train(run_dir, expert, pretrain_steps: int, episodes: int, name: str) -> dict:
    sets = (f"run.name={name}", f"learner.pretrain_steps={pretrain_steps}", "learner.weights_every=5")
    sets += (
        "learner.batch_size=8",
        "replay.min_size=8",
        "run.success_window=5",
        "learner.checkpoint_seconds=5",
    )
    cmd = train_command(run_dir, expert, "--actors", "1", "--episodes", str(episodes), "--json", sets=sets)
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(RunDir(run_dir).summary.read_text())


def first_selfplay(run_dir) -> tuple[int, int]:
    found = FIRST_SELFPLAY.findall((RunDir(run_dir).log("learner")).read_text())
    assert found, "the learner never logged its first self-play weights"
    version, step = found[0]
    return int(version), int(step)


def logged_selfplay_versions(run_dir) -> np.ndarray:
    cfg = load_config(RunDir(run_dir).config)
    spec = WireSpec.from_config(cfg)
    log = SegmentLog(RunDir(run_dir).replay_storage(cfg) / "selfplay")
    return np.array(
        [decode_transition(item, spec).policy_version for kind, item in log.replay() if kind == "record"]
    )


@pytest.mark.slow
def test_selfplay_starts_after_pretraining_and_records_continue(tmp_path, expert_file):
    run_dir = tmp_path / "run"
    pretrain = 20
    first = train(run_dir, expert_file, pretrain, episodes=5, name="ci-phases")
    version, step = first_selfplay(run_dir)
    assert step == pretrain
    rows = read_episodes(RunDir(run_dir).episodes)
    n1 = len(rows["episode"])
    assert n1 >= 5, "fewer episode records than the episodes the supervisor counted"
    assert (rows["policy_version"] >= version).all() and (rows["learner_step"] >= pretrain).all(), rows
    versions = logged_selfplay_versions(run_dir)
    assert len(versions) > 0 and (versions >= version).all(), "a self-play transition predates self-play"
    assert first["curve"][0]["policy_version"] >= version and first["curve"][-1]["episodes"] == n1
    before = RunDir(run_dir).episodes.read_bytes()

    second = train(run_dir, expert_file, pretrain, episodes=3, name="ci-phases")  # continue the run
    after = RunDir(run_dir).episodes.read_bytes()
    assert after.startswith(before) and len(after) > len(before), "records were rewritten, not appended"
    rows = read_episodes(RunDir(run_dir).episodes)
    keys = list(zip(rows["actor"], rows["incarnation"], rows["episode"], strict=True))
    assert len(keys) == len(set(keys)), "an episode was recorded twice"
    continued = set(rows["incarnation"][n1:].tolist())
    assert len(continued) == 1 and min(continued) > max(rows["incarnation"][:n1]), (
        "a new incarnation continues"
    )
    curve = second["curve"]
    assert curve[-1]["episodes"] == len(keys) and second["success_window"] == 5
    assert curve[-1]["success_rate"] == pytest.approx(moving_average(rows["success"], 5)[-1], abs=1e-4)


@pytest.mark.slow
def test_zero_pretrain_steps_goes_straight_to_selfplay(tmp_path, expert_file):
    run_dir = tmp_path / "run"
    summary = train(run_dir, expert_file, 0, episodes=2, name="ci-nopretrain")
    assert first_selfplay(run_dir) == (1, 0)
    assert summary["episodes"] >= 2 and summary["curve"][0]["policy_version"] >= 1
