"""Helpers and fixtures shared by the tests: free ports, the tiny config, the ``asrse3`` CLI runner, synthetic
scenes, transitions and batches.

Test modules import the helpers with ``from conftest import ...`` (pytest puts ``tests/`` on ``sys.path``);
the fixtures (``expert_file``, ``port``, ``tiny_cfg``, ``keep_torch_threads``) need no import.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from common.config import Config, load_config
from common.ops.supervisor import free_port
from common.transition import Observation, Transition, TransitionBatch, in_hand_channels
from common.wire import WireSpec

__all__ = [
    "ROOT",
    "TINY",
    "block_scene",
    "cli_command",
    "episode",
    "free_port",
    "mask_scenes",
    "random_batch",
    "run_cli",
    "start_cli",
    "tiny_config",
    "train_command",
]

ROOT = Path(__file__).resolve().parents[1]
TINY = ["model.width=0.125", "learner.device=cpu"]
"""The small model most tests build: a width-0.125 network on the CPU (``--set`` overrides)."""


def tiny_config(*overrides: str) -> Config:
    """The default config with :data:`TINY` and then ``overrides`` applied (``section.key=value`` each)."""
    return load_config(None, [*TINY, *overrides])


def cli_command(*args: str) -> list[str]:
    """The command line of ``asrse3 ARGS...`` run with this interpreter (no installed script needed)."""
    return [sys.executable, "-m", "common.cli", *args]


def train_command(run_dir: Path, expert: Path, *args: str, sets: tuple[str, ...] = ()) -> list[str]:
    """The command line of ``asrse3 train`` over the default config and ``expert`` into ``run_dir``, with the
    small model (``model.width=0.125``) and no greedy evaluations (``run.eval_episodes=0``: they cost a run
    ~20 s; ``sets`` can turn them on), then ``args`` and a ``--set`` for each of ``sets``."""
    config = str(ROOT / "deploy/configs/default.yaml")
    cmd = cli_command("train", "--config", config, "--expert", str(expert), "--run-dir", str(run_dir), *args)
    for setting in ("model.width=0.125", "run.eval_episodes=0", *sets):
        cmd += ["--set", setting]
    return cmd


def _cli_env() -> dict[str, str]:
    # one OpenMP thread per subprocess: several of them share the test machine's cores
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def start_cli(*args: str, **popen: object) -> subprocess.Popen:
    """``asrse3 ARGS...`` as a background process, text stdout/stderr piped unless ``popen`` says otherwise."""
    options = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True, "env": _cli_env(), **popen}
    return subprocess.Popen(cli_command(*args), **options)


def run_cli(*args: str, timeout: float = 120.0, **run: object) -> subprocess.CompletedProcess:
    """``asrse3 ARGS...`` to completion from the repository root: ``.returncode``, ``.stdout``, ``.stderr``."""
    options = {"capture_output": True, "text": True, "cwd": ROOT, "env": _cli_env(), **run}
    return subprocess.run(cli_command(*args), timeout=timeout, **options)


def block_scene(rng: np.random.Generator, b: int, blocks: int = 3, noise: float = 0.01) -> np.ndarray:
    """``b`` 90×90 heightmaps (metres): uniform noise up to ``noise`` plus ``blocks`` boxes of random size and
    height 2–9 cm each, whose sharp edges exercise crops and rounding."""
    hm = (rng.random((b, 90, 90)) * noise).astype(np.float32)
    for i in range(b):
        for _ in range(blocks):
            r, c, h, w = rng.integers(0, 80), rng.integers(0, 80), rng.integers(5, 30), rng.integers(5, 30)
            hm[i, r : r + h, c : c + w] += rng.uniform(0.02, 0.09)
    return hm


def random_batch(
    rng: np.random.Generator, rows: int, action_space: str = "xyt", top: float = 0.12
) -> TransitionBatch:
    """``rows`` random transitions with values in range (heights up to ``top`` metres, grid actions < 8)."""
    c = in_hand_channels(action_space)
    n = 3 if action_space == "xyt" else 6
    hm = rng.uniform(0.0, top, (rows, 90, 90)).astype(np.float32)
    return TransitionBatch(
        heightmap=hm,
        in_hand=rng.uniform(0.0, top, (rows, c, 24, 24)).astype(np.float32),
        holding=rng.random(rows) < 0.5,
        action=rng.integers(0, 8, (rows, n)),
        reward=(rng.random(rows) < 0.2).astype(np.float32),
        done=rng.random(rows) < 0.2,
        next_heightmap=np.roll(hm, 1, axis=0),
        next_in_hand=rng.uniform(0.0, top, (rows, c, 24, 24)).astype(np.float32),
        next_holding=rng.random(rows) < 0.5,
        step_left=rng.integers(0, 10, rows),
        expert=np.ones(rows, dtype=bool),
    )


def episode(
    rng: np.random.Generator, steps: int, expert: bool = False, spec: WireSpec | None = None
) -> list[Transition]:
    """An episode's transitions whose next_obs is the following step's obs, as an env produces them; step
    ``i`` has action ``(i, i + 1, i % 8)``, the last one reward 1 and done (shapes of ``spec``, default x-y-θ)."""
    spec = spec or WireSpec.from_config(load_config(None))
    obs = [
        Observation(
            rng.uniform(0, 0.2, spec.heightmap_shape).astype(np.float32),
            rng.uniform(0, 0.2, spec.in_hand_shape).astype(np.float32),
            bool(i % 2),
        )
        for i in range(steps + 1)
    ]
    last = steps - 1
    return [
        Transition(
            obs[i], np.array([i, i + 1, i % 8]), float(i == last), i == last, obs[i + 1], steps - i, expert
        )
        for i in range(steps)
    ]


@pytest.fixture(scope="session")
def expert_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2s expert dataset (64 transitions, seed 0) made once per test session by the real ``asrse3 expert``;
    tests only read it (copy it first to change it)."""
    out = tmp_path_factory.mktemp("expert") / "2s.expert"
    args = ("--task", "2s", "--transitions", "64", "--workers", "1", "--seed", "0", "--out", str(out))
    done = run_cli("expert", *args, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return out


@pytest.fixture
def port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for a Zenoh endpoint)."""
    return free_port()


@pytest.fixture
def tiny_cfg() -> Config:
    """:func:`tiny_config` with no further overrides."""
    return tiny_config()


@pytest.fixture
def keep_torch_threads():
    """Restore torch's thread count after a test that lets code under test change it."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session", autouse=True)
def runs_folder_untouched():
    """The suite writes only into temp folders: a test whose role falls back to the default run folder
    (``runs/<run.name>`` under the repository) would mix its files into a user's runs."""
    runs = ROOT / "runs"
    before = set(runs.rglob("*")) if runs.is_dir() else set()
    yield
    after = set(runs.rglob("*")) if runs.is_dir() else set()
    new = sorted(str(p.relative_to(ROOT)) for p in after - before)
    assert not new, f"tests wrote into the repository's run folder: {new[:10]}"


def mask_scenes(task: str, n: int, seed: int) -> list:
    """``n`` start scenes of ``task`` (PICK states) and, after a random on-object pick, the scene holding it
    (PLACE states): real pybullet observations for the action-mask tests."""
    import numpy as np

    from actor.env.env import make
    from learner.agent import random_actions

    env = make(task, "xyt", seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    try:
        for _ in range(n):
            obs = env.reset()
            out.append(obs)
            held, _, done, _ = env.step(
                random_actions(obs.heightmap[None], env.grid, rng, tiny_config().agent)[0]
            )
            if held.holding and not done:
                out.append(held)
    finally:
        env.close()
    return out
