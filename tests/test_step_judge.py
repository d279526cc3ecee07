"""The simulator-judged step metric: real h4 expert episodes in pybullet, the expert's actions, wrong ones and
equivalent ones (a 90° cube grasp, another of the interchangeable cubes)."""

from __future__ import annotations

import numpy as np
import pytest

from actor.env.expert import pick_action
from actor.step_judge import close_probes, episode_probes, equivalent, judge, structure
from common.config import load_config

SEED = 100  # an env seed whose h4 expert episode is valid (10 construction steps)


@pytest.fixture(scope="module")
def probes():
    cfg = load_config(None, ["env.task=h4"])
    out = episode_probes(cfg.env, cfg.expert, SEED)
    assert [pr.step_left for pr in out] == list(range(9, -1, -1))
    yield out
    close_probes(out)


def _far_floor(heightmap: np.ndarray) -> tuple[int, int]:
    """The pixel of ``heightmap`` farthest from every pixel higher than 5 mm (empty floor)."""
    occupied = np.argwhere(heightmap > 0.005)
    grid = np.argwhere(np.ones_like(heightmap, dtype=bool))
    dist = np.abs(grid[:, None, :] - occupied[None]).max(axis=2).min(axis=1)
    px, py = grid[np.argmax(dist)]
    return int(px), int(py)


def test_the_experts_own_actions_are_right(probes):
    verdicts = [judge(pr, pr.action) for pr in probes]
    assert all(v.right for v in verdicts), [v.reason for v in verdicts]
    assert [v.reason for v in verdicts] == ["on schedule"] * 9 + ["goal"]
    assert [v.primitive for v in verdicts] == ["pick", "place"] * 5


def test_judging_restores_the_state(probes):
    pr = probes[4]
    pr.env.restore((*pr.snapshot[:2], 0, pr.obs))
    before = structure(pr.env, pr.separation)
    assert equivalent(before, pr.targets[0]) is False  # the state before the step is not the next one
    assert judge(pr, pr.action).right
    assert equivalent(structure(pr.env, pr.separation), before)
    assert judge(pr, pr.action).right  # the same outcome twice


def test_a_cube_placed_on_far_floor_when_the_stack_needs_it_is_wrong(probes):
    # step_left 2: the expert puts the last upper cube on the brick; far empty floor leaves it a floor cube.
    pr = next(p for p in probes if p.step_left == 2)
    assert pr.primitive == "place"
    px, py = _far_floor(pr.obs.heightmap)
    assert np.abs(np.array([px, py]) - pr.action[:2]).max() > 20
    verdict = judge(pr, np.array([px, py, pr.action[2]]))
    assert (verdict.right, verdict.reason) == (False, "no change")  # a floor cube again, as before the pick


def test_a_pick_of_empty_floor_is_wrong(probes):
    for pr in (p for p in probes if p.primitive == "pick"):
        px, py = _far_floor(pr.obs.heightmap)
        verdict = judge(pr, np.array([px, py, 0]))
        assert (verdict.right, verdict.reason) == (False, "empty grasp")


def test_a_quarter_turned_cube_grasp_and_another_cube_are_right(probes):
    first = probes[0]  # step_left 9: pick the first cube that goes on the base
    turned = first.action.copy()
    turned[2] = (turned[2] + 4) % 8  # 4 of 8 bins over π: 90°
    assert judge(first, turned).right
    env = first.env
    env.restore((*first.snapshot[:2], 0, first.obs))
    cubes = [k for k, o in enumerate(env.objects) if o.kind == "cube"]
    others = [pick_action(env, k) for k in cubes]
    others = [a for a in others if np.abs(a[:2] - first.action[:2]).max() > 5]
    assert len(others) >= 2
    assert all(judge(first, a).right for a in others)
    # the brick is no cube: picking it first is wrong
    brick = next(k for k, o in enumerate(env.objects) if o.kind == "brick")
    env.restore((*first.snapshot[:2], 0, first.obs))
    assert not judge(first, pick_action(env, brick)).right


def test_the_probes_replay_the_episode_the_dataset_holds(tmp_path):
    """Reading a state's structure runs pybullet's collision detection, whose contact cache changes later
    physics: read during the episode, it made seed 0's canonical h4 episode end differently from the file."""
    from conftest import run_cli

    from actor.expert_gen import episode_seed
    from common.config import config_from_dict
    from learner.batches import load_expert

    out = tmp_path / "canon.expert"
    args = "expert --task h4 --transitions 10 --seed 0 --workers 1 --set expert.canonical_theta=true".split()
    done = run_cli(*args, "--out", str(out))
    assert done.returncode == 0, done.stderr
    header, data = load_expert(out)
    cfg = config_from_dict({"env": header["config"]["env"], "expert": header["config"]["expert"]})
    assert cfg.expert.canonical_theta
    replayed = episode_probes(cfg.env, cfg.expert, episode_seed(0, 0))
    assert len(replayed) == 10
    np.testing.assert_array_equal(np.stack([pr.action for pr in replayed]), data.action[:10])
    close_probes(replayed)
