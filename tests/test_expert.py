"""Deconstruction expert and expert generation on real pybullet scenes and real dataset files."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, cli_command

from actor.env import BlockEnv, make
from actor.env.expert import Deconstruction, expert_episode, separated
from actor.expert_gen import _ctrl_c_held, generate
from common.config import Config, ExpertConfig
from common.dataset import read_dataset, scan_dataset
from common.geometry import projection, rotated_crop
from common.transition import TransitionBatch


def _valid_episode(
    task: str, action_space: str = "xyt", seed: int = 0, tries: int = 5
) -> tuple[BlockEnv, TransitionBatch, Deconstruction]:
    cfg = ExpertConfig()
    for k in range(tries):
        env = make(task, action_space, seed=seed + k)
        batch, decon = expert_episode(env, cfg)
        if batch is not None:
            return env, batch, decon
        env.close()
    raise AssertionError(f"no valid {task} deconstruction in {tries} seeds (last: {decon.invalid})")


@pytest.mark.parametrize("task", ["2s", "4h1", "imh3"])
def test_reversed_episode_rebuilds_the_goal(task: str) -> None:
    env, batch, decon = _valid_episode(task)
    n, t = len(env.objects), len(batch)
    assert 2 * (n - 1) <= t <= 2 * n
    # The construction episode starts from the scattered end of the deconstruction, empty-handed.
    assert separated(np.array([pos for pos, _ in env.object_poses()]), ExpertConfig().separation)
    assert not batch.holding[0] and np.array_equal(batch.heightmap[0], decon.steps[-1].next_obs.heightmap)
    np.testing.assert_array_equal(batch.holding, np.arange(t) % 2 == 1)
    np.testing.assert_array_equal(batch.next_holding, np.arange(t) % 2 == 0)
    np.testing.assert_array_equal(batch.reward, (np.arange(t) == t - 1).astype(np.float32))
    np.testing.assert_array_equal(batch.done, np.arange(t) == t - 1)
    np.testing.assert_array_equal(batch.step_left, np.arange(t)[::-1])
    np.testing.assert_array_equal(batch.next_heightmap[:-1], batch.heightmap[1:])
    np.testing.assert_array_equal(batch.next_in_hand[:-1], batch.in_hand[1:])
    assert batch.expert.all()
    # Executing the construction actions from the scattered scene rebuilds the goal: reward 1 and done.
    env.steps = 0  # a new (construction) episode's step budget
    for k in range(t):
        _, reward, done, info = env.step(batch.action[k])
        assert info["grasped"] == bool(batch.next_holding[k]), f"step {k}: {info}"
        assert done == (k == t - 1) and reward == float(k == t - 1), f"step {k}: {info}"
    env.close()


def test_actions_are_grid_actions_and_in_hand_images_are_construction_crops() -> None:
    env, batch, _ = _valid_episode("4s", seed=10)
    grid = env.grid
    for a in batch.action:
        np.testing.assert_array_equal(grid.validate(a), a)
        np.testing.assert_array_equal(grid.from_pose(grid.to_pose(a, z=0.05)), a)
    picks = ~batch.holding  # construction PICKs: s' holds what the pick at that pose cropped from s
    for k in np.nonzero(picks)[0]:
        px, py, th = batch.action[k]
        want = rotated_crop(batch.heightmap[k][None], px, py, grid.thetas[th])[0]
        np.testing.assert_allclose(batch.next_in_hand[k, 0], want, atol=1e-6)
        assert batch.next_in_hand[k].max() > 0.02  # the crop shows the picked block
    assert not batch.in_hand[picks].any() and not batch.next_in_hand[~picks].any()
    env.close()


def test_6dof_in_hand_images_are_projections() -> None:
    env, batch, _ = _valid_episode("2s", "6dof", seed=20)
    grid = env.grid
    assert batch.action.shape[1] == 6 and batch.in_hand.shape[1:] == (3, 24, 24)
    for k in np.nonzero(~batch.holding)[0]:
        px, py, th, z, phi, psi = batch.action[k]
        want = projection(
            batch.heightmap[k][None], px, py, grid.zs[z], grid.thetas[th], grid.phis[phi], grid.psis[psi],
            grid.resolution,
        )[0]  # fmt: skip
        np.testing.assert_allclose(batch.next_in_hand[k], want, atol=1e-5)
        assert batch.next_in_hand[k].sum() > 0
    env.close()


def _cfg(task: str = "2s") -> Config:
    return dataclasses.replace(Config(), env=dataclasses.replace(Config().env, task=task))


def _cli(*args: str) -> list[str]:
    return cli_command("expert", "--task", "2s", "--seed", "3", *args)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ref") / "2s.expert"
    summary = generate(_cfg(), path, transitions=40, workers=1, seed=3)
    assert summary["transitions"] >= 40 and not summary["interrupted"]
    return path


def test_generation_is_deterministic_for_any_worker_count(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "2s.expert"
    run = subprocess.run(
        _cli("--transitions", "40", "--workers", "2", "--out", str(out), "--json"),
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert set(summary) >= {"episodes", "valid_rate", "transitions", "seconds", "env_steps_per_s"}
    assert summary["transitions"] >= 40 and summary["valid_rate"] > 0.9
    assert "transitions/s" in run.stderr and "valid_rate" in run.stderr
    assert out.read_bytes() == reference.read_bytes()
    header, batch = read_dataset(out)
    assert header["task"] == "2s" and header["counts"]["transitions"] == len(batch) == summary["transitions"]
    assert header["counts"]["episodes"] == int(batch.done.sum())


def test_resume_after_a_killed_run_and_a_torn_file(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "2s.expert"
    proc = subprocess.Popen(_cli("--transitions", "40", "--workers", "2", "--out", str(out)), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and not (out.exists() and len(scan_dataset(out).chunks) >= 3):
        time.sleep(0.05)
    proc.kill()
    proc.wait(timeout=30)
    kept = len(scan_dataset(out).chunks)
    assert kept >= 3
    generate(_cfg(), out, transitions=40, workers=1, seed=3)
    assert out.read_bytes() == reference.read_bytes()
    raw = reference.read_bytes()
    torn = tmp_path / "torn.expert"
    torn.write_bytes(raw[: scan_dataset(reference).chunks[4].offset + 50])
    generate(_cfg(), torn, transitions=40, workers=1, seed=3)
    assert torn.read_bytes() == raw


def test_ctrl_c_held_defers_a_sigint_that_lands_on_another_thread() -> None:
    """A Ctrl-C sent to the process may be taken by any thread that does not block it (the pool's helper
    threads), and Python then raises KeyboardInterrupt on the main thread wherever it is. Inside the held
    block it must wait until the block is done (the chunk written and counted), then be raised."""
    fire = threading.Event()
    helper = threading.Thread(target=lambda: (fire.wait(), os.kill(os.getpid(), signal.SIGINT)))
    helper.start()  # started before the block, as the pool's threads are
    # KeyboardInterrupt on SIGINT as in a terminal, whatever handler the process running pytest has
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    done = []
    try:
        with pytest.raises(KeyboardInterrupt), _ctrl_c_held():
            fire.set()
            helper.join()
            for i in range(100_000):  # bytecode boundaries, where Python runs a pending handler
                done.append(i)
            done.append("end")
    finally:
        signal.signal(signal.SIGINT, previous)
    assert done[-1] == "end"


def test_ctrl_c_keeps_finished_episodes(tmp_path: Path) -> None:
    out = tmp_path / "2s.expert"
    # Ctrl-C as in a terminal: a shell's background job inherits SIGINT ignored, and Python then never raises
    # KeyboardInterrupt, so the child gets the default disposition back whoever started the tests.
    proc = subprocess.Popen(_cli("--transitions", "100000", "--workers", "2", "--out", str(out), "--json"),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and not (out.exists() and len(scan_dataset(out).chunks) >= 2):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGINT)
    stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130
    summary = json.loads(stdout.strip().splitlines()[-1])
    header, batch = read_dataset(out)
    assert summary["interrupted"] and summary["transitions"] == len(batch) >= 4
    assert batch.done[-1]  # whole episodes only


def test_a_failed_try_is_taken_back_and_not_recorded() -> None:
    """h4 seed 19: one expert step needs a second candidate. Only the kept try is recorded: the episode
    is valid, each recorded state is the one the previous kept step led to, and g alternates."""
    env = make("h4", seed=19)
    tries = []
    step = env.step
    env.step = lambda action, primitive=None: tries.append(np.array(action)) or step(action, primitive)
    batch, decon = expert_episode(env, ExpertConfig())
    assert decon.invalid is None and len(tries) > len(decon.steps)
    assert all(any(np.array_equal(s.action, t) for t in tries) for s in decon.steps)
    for prev, nxt in zip(decon.steps, decon.steps[1:], strict=False):
        assert nxt.obs is prev.next_obs
    assert [s.info["grasped"] for s in decon.steps] == [k % 2 == 0 for k in range(len(decon.steps))]
    np.testing.assert_array_equal(batch.next_heightmap[:-1], batch.heightmap[1:])
    env.close()


def _theta_bins(task: str, canonical: bool, episodes: int = 6) -> tuple[np.ndarray, list[TransitionBatch]]:
    cfg, bins, batches = ExpertConfig(canonical_theta=canonical), [], []
    for seed in range(episodes):
        env = make(task, "xyt", seed=seed)
        batch, _ = expert_episode(env, cfg)
        env.close()
        if batch is not None:
            bins.append(batch.action[:, 2])
            batches.append(batch)
    return np.concatenate(bins), batches


def test_canonical_theta_keeps_every_cube_label_in_the_first_quarter_turn_and_still_builds() -> None:
    """4s holds cubes only: every pick and place label falls in bins 0..3 of 8, and the episodes are valid
    constructions (executed again in pybullet, they rebuild the goal); without the key half fall in 4..7."""
    plain, _ = _theta_bins("4s", canonical=False)
    folded, batches = _theta_bins("4s", canonical=True)
    assert len(plain) >= 20 and len(folded) >= 20
    assert (folded < 4).all(), folded
    assert (plain >= 4).mean() > 0.25, plain
    env = make("4s", "xyt", seed=0)
    try:
        batch, _ = expert_episode(env, ExpertConfig(canonical_theta=True))
        env.steps = 0
        for k in range(len(batch)):
            _, reward, done, info = env.step(batch.action[k])
            assert info["grasped"] == bool(batch.next_holding[k]), f"step {k}: {info}"
        assert done and reward == 1.0
    finally:
        env.close()


def test_canonical_theta_is_x_y_theta_only_and_absent_from_old_headers() -> None:
    from actor.expert_gen import dataset_header
    from common.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="canonical_theta"):
        load_config(None, ["env.action_space=6dof", "expert.canonical_theta=true"])
    assert "canonical_theta" not in dataset_header(load_config(None), 0)["config"]["expert"]
    assert dataset_header(load_config(None, ["expert.canonical_theta=true"]), 0)["config"]["expert"][
        "canonical_theta"
    ]
