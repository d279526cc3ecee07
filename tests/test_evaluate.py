"""Greedy evaluation of a checkpoint: Wilson interval, a real tiny checkpoint, workers, CLI, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import tiny_config

from actor.cli import eval_main
from actor.env.env import make
from actor.env.expert import pick_action
from actor.evaluate import (
    FAILURE_CLASSES,
    StepEvents,
    diagnostics,
    evaluate,
    failure_class,
    format_result,
    read_policy_state,
    wilson_interval,
)
from actor.policy import ArchitectureMismatch
from common.config import load_config
from learner.agent import Agent
from learner.checkpoint import CheckpointError, save_checkpoint

pytestmark = pytest.mark.usefixtures("keep_torch_threads")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    cfg = tiny_config("env.task=2s")
    torch.manual_seed(0)
    agent = Agent(cfg)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.ckpt"
    return save_checkpoint(path, cfg, agent.state_dict(), {"step": 7, "version": 3})


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    assert wilson_interval(0, 20)[0] == 0.0 and 0.0 < wilson_interval(0, 20)[1] < 0.2
    assert wilson_interval(20, 20)[1] == 1.0 and 0.8 < wilson_interval(20, 20)[0] < 1.0
    assert wilson_interval(0, 0) == (0.0, 1.0)


def _check_result(result: dict, episodes: int) -> None:
    assert result["episodes"] == episodes and result["task"] == "2s" and result["step"] == 7
    assert 0 <= result["successes"] <= episodes
    assert result["success_rate"] == result["successes"] / episodes
    lo, hi = result["ci95"]
    assert 0.0 <= lo <= result["success_rate"] <= hi <= 1.0
    assert 1.0 <= result["mean_length"] <= 10.0
    assert sum(result["failures"].values()) == episodes - result["successes"]
    assert list(result["failure_classes"]) == list(FAILURE_CLASSES)
    assert sum(result["failure_classes"].values()) == episodes - result["successes"]
    assert sum(result["success_by_steps_left"].values()) == result["successes"]
    assert all(0 <= n <= episodes for n in result["episodes_with_event"].values())


def test_evaluate_tiny_checkpoint_is_well_formed_and_independent_of_workers(checkpoint):
    one = evaluate(None, checkpoint, "2s", episodes=4, workers=1, seed=3)
    _check_result(one, 4)
    two = evaluate(None, checkpoint, "2s", episodes=4, workers=2, seed=3)
    _check_result(two, 4)
    assert (one["successes"], one["mean_length"], one["failures"]) == (
        two["successes"],
        two["mean_length"],
        two["failures"],
    )


def test_eval_cli_prints_json(checkpoint, capsys):
    assert eval_main(["--checkpoint", str(checkpoint), "--episodes", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    _check_result(result, 2)


def test_eval_refuses_bad_input(checkpoint, tmp_path, capsys):
    with pytest.raises(CheckpointError, match="does not exist"):
        evaluate(None, tmp_path / "missing.ckpt")
    torn = tmp_path / "torn.ckpt"
    torn.write_bytes(checkpoint.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match="truncated"):
        read_policy_state(torn)
    with pytest.raises(CheckpointError, match="truncated"):
        evaluate(None, torn, episodes=1)
    with pytest.raises(ValueError, match="unknown task"):
        evaluate(None, checkpoint, "7s", episodes=1)
    with pytest.raises(ArchitectureMismatch, match="architecture"):
        evaluate(load_config(None, ["model.width=0.25"]), checkpoint, episodes=1)
    assert eval_main(["--checkpoint", str(tmp_path / "missing.ckpt")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_read_policy_state_returns_the_online_nets(tmp_path):
    cfg = tiny_config("env.task=2s")
    agent = Agent(cfg)
    with torch.no_grad():
        for p in agent.target.parameters():
            p.zero_()
    path = save_checkpoint(tmp_path / "c.ckpt", cfg, agent.state_dict(), {"step": 1, "version": 1})
    got_cfg, tensors, counters = read_policy_state(path)
    assert got_cfg == cfg and counters["version"] == 1
    own = agent.nets.state_dict()
    assert set(tensors) == set(own) and all(torch.equal(tensors[k], own[k]) for k in own)


def _scripted(task: str, seed: int, actions) -> tuple[StepEvents, dict]:
    """Run ``actions`` (each a function of the env giving grid indices) in a real ``task`` episode, watched."""
    cfg = tiny_config(f"env.task={task}")
    env = make(task, seed=seed, config=cfg.env)
    try:
        env.reset()
        watch, info = StepEvents(env, cfg.expert.separation), {}
        for action in actions:
            a = action(env)
            watch.before_step()
            _, _, _, info = env.step(a)
            watch.after_step(info)
    finally:
        env.close()
    return watch, info


def test_a_pick_of_empty_floor_is_an_empty_grasp():
    corner = lambda env: np.array([2, 2, 0])  # noqa: E731 - the 4s scatter keeps this corner empty
    watch, info = _scripted("4s", 3, [corner, corner])
    assert dict(watch.counts) == {"empty_grasp": 2} and info["primitive"] == "pick"
    assert failure_class(info["invalid_reason"], watch.counts) == "empty_grasp"


def test_a_cube_put_back_where_it_was_picked_is_no_change():
    first = {}
    same = lambda env: first.setdefault("a", pick_action(env, 0))  # noqa: E731
    watch, info = _scripted("4s", 3, [same, same])
    assert dict(watch.counts) == {"no_change": 1} and info["primitive"] == "place"
    assert failure_class(None, watch.counts) == "no_change"
    # the same pick, then a place on another cube: a stack, not "no change"
    watch, _ = _scripted("4s", 3, [lambda env: pick_action(env, 0), lambda env: pick_action(env, 1)])
    assert not watch.counts


def test_failure_class_precedence_and_diagnostics_table():
    assert failure_class("roof tipped over", {"no_change": 3}) == "invalid"
    assert failure_class(None, {"empty_grasp": 1, "knocked_over": 1}) == "knocked_over"
    assert failure_class(None, {"empty_grasp": 4, "no_change": 1}) == "no_change"
    assert failure_class(None, {}) == "step_cap"
    runs = [
        {"success": True, "length": 7, "events": {}, "class": None},
        {"success": True, "length": 10, "events": {"empty_grasp": 2}, "class": None},
        {"success": False, "length": 10, "events": {"empty_grasp": 3}, "class": "empty_grasp"},
    ]
    d = diagnostics(runs, 10)
    assert d["success_by_steps_left"] == {3: 1, 0: 1}
    assert d["failure_classes"]["empty_grasp"] == 1 and d["events"]["empty_grasp"] == 5
    assert d["episodes_with_event"]["empty_grasp"] == 2
    result = {"task": "4s", "action_space": "xyt", "step": 1, "success_rate": 2 / 3, "ci95": [0.2, 0.9]}
    result |= {"episodes": 3, "mean_length": 9.0, "failures": {"step cap": 1}, "seconds": 1.0}
    text = format_result(result | d | {"steps_per_s": 27.0, "workers": 1})
    assert "empty_grasp" in text and "successes by steps left (of 10): 3: 1, 0: 1" in text
