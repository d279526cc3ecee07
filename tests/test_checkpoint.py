"""Learner checkpoints: exact round trip of nets, targets, optimisers and RNG; clear errors on bad files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.config import config_from_dict, load_config
from common.dataset import DatasetWriter, make_header
from common.transition import TransitionBatch
from learner.agent import Agent
from learner.checkpoint import (
    CheckpointError,
    load_checkpoint,
    read_checkpoint,
    read_header,
    restore_rng,
    save_checkpoint,
)

TINY = ["model.width=0.0625", "learner.batch_size=4", "learner.threads=1", "learner.lr=0.001"]


def synthetic_batch(n: int, seed: int = 0) -> TransitionBatch:
    """Random but valid x-y-θ transitions (a block on the floor, its pixel as the action)."""
    rng = np.random.default_rng(seed)
    hm = np.zeros((n, 90, 90), np.float32)
    px, py = rng.integers(10, 80, n), rng.integers(10, 80, n)
    for i in range(n):
        hm[i, px[i] - 3 : px[i] + 3, py[i] - 3 : py[i] + 3] = 0.03
    return TransitionBatch(
        heightmap=hm,
        in_hand=np.zeros((n, 1, 24, 24), np.float32),
        holding=rng.random(n) < 0.5,
        action=np.stack([px, py, rng.integers(0, 8, n)], axis=1),
        reward=(rng.random(n) < 0.5).astype(np.float32),
        done=rng.random(n) < 0.5,
        next_heightmap=hm[::-1].copy(),
        next_in_hand=np.zeros((n, 1, 24, 24), np.float32),
        next_holding=rng.random(n) < 0.5,
        step_left=np.ones(n, np.int64),
        expert=np.ones(n, bool),
    )


@pytest.fixture(scope="module")
def trained():
    cfg = load_config(None, TINY)
    torch.manual_seed(0)
    agent = Agent(cfg)
    for k in range(2):
        agent.update(synthetic_batch(4, seed=k))
    return cfg, agent


def _assert_state_equal(a: dict, b: dict) -> None:
    for name in ("nets", "target"):
        assert a[name].keys() == b[name].keys()
        for key in a[name]:
            assert torch.equal(a[name][key], b[name][key]), f"{name}.{key} differs"
    for oa, ob in zip(a["optimizers"], b["optimizers"], strict=True):
        assert oa["param_groups"] == ob["param_groups"]
        for pid, sa in oa["state"].items():
            for key, value in sa.items():
                assert torch.equal(value, ob["state"][pid][key]), f"optimizer state {pid}.{key} differs"


def test_round_trip_restores_everything(trained, tmp_path):
    cfg, agent = trained
    path = tmp_path / "sub" / "a.ckpt"
    rng_before = torch.get_rng_state()
    save_checkpoint(path, cfg, agent.state_dict(), {"step": agent.step, "version": 7}, {"note": "x"})
    expected_draw = torch.rand(5)
    assert [p.name for p in path.parent.iterdir()] == ["a.ckpt"], "a temporary file was left behind"

    header = read_header(path)
    assert header.counters == {"step": 2, "version": 7}
    assert header.extra == {"note": "x"}
    assert config_from_dict(header.config) == cfg
    assert header.agent == {}, "read_header must not load tensors"

    ckpt = load_checkpoint(path, cfg)
    fresh = Agent(cfg)
    fresh.load_state_dict(ckpt.agent)
    assert fresh.step == agent.step == 2
    _assert_state_equal(agent.state_dict(), fresh.state_dict())
    assert torch.equal(ckpt.rng["torch"], rng_before)
    restore_rng(ckpt.rng)
    assert torch.equal(torch.rand(5), expected_draw), "the torch RNG stream did not come back"

    # the restored agent trains on exactly like the original
    batch = synthetic_batch(4, seed=9)
    agent_copy_state = agent.state_dict()
    agent.update(batch)
    fresh.update(batch)
    _assert_state_equal(agent.state_dict(), fresh.state_dict())
    assert agent_copy_state["step"] == 2


def test_overwrite_is_atomic_replace(trained, tmp_path):
    cfg, agent = trained
    path = tmp_path / "a.ckpt"
    save_checkpoint(path, cfg, agent.state_dict(), {"step": 1})
    save_checkpoint(path, cfg, agent.state_dict(), {"step": 2})
    assert read_header(path).counters["step"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.ckpt"]


def test_other_architecture_is_refused(trained, tmp_path):
    cfg, agent = trained
    path = tmp_path / "small.ckpt"
    save_checkpoint(path, cfg, agent.state_dict(), {"step": agent.step})
    other = load_config(None, [*TINY, "model.width=0.125"])
    with pytest.raises(
        CheckpointError,
        match=r"small\.ckpt' is for arch [0-9a-f]{16} .*width=0\.0625.* but this config builds [0-9a-f]{16} .*width=0\.125",
    ):
        load_checkpoint(path, other)
    sixdof = load_config(None, [*TINY, "env.action_space=6dof"])
    with pytest.raises(CheckpointError, match="asrse3/xyt .* but this config builds .*asrse3/6dof"):
        load_checkpoint(path, sixdof)


def test_truncated_and_corrupt_files_are_refused(trained, tmp_path):
    cfg, agent = trained
    path = tmp_path / "full.ckpt"
    save_checkpoint(path, cfg, agent.state_dict(), {"step": agent.step})
    raw = path.read_bytes()

    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match=r"cut\.ckpt' is truncated: payload has \d+ of \d+ bytes"):
        read_checkpoint(cut)
    cut.write_bytes(raw[:30])
    with pytest.raises(CheckpointError, match=r"cut\.ckpt' is truncated: header"):
        read_checkpoint(cut)
    cut.write_bytes(raw[:5])
    with pytest.raises(CheckpointError, match="file too short"):
        read_header(cut)

    flipped = bytearray(raw)
    flipped[-100] ^= 0xFF
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match=r"bad\.ckpt': payload checksum mismatch"):
        read_checkpoint(bad)

    with pytest.raises(CheckpointError, match=r"missing\.ckpt' does not exist"):
        read_checkpoint(tmp_path / "missing.ckpt")


def test_wrong_file_type_is_refused(tmp_path):
    cfg = load_config(None, TINY)
    dataset = tmp_path / "expert.ds"
    with DatasetWriter(dataset, make_header("2s", "xyt", cfg.to_dict(), {})) as w:
        w.append(synthetic_batch(2))
    with pytest.raises(CheckpointError, match=r"expert\.ds' is not a learner checkpoint: bad magic"):
        read_checkpoint(dataset)
    text = tmp_path / "notes.ckpt"
    text.write_text("this is not a checkpoint at all, just some text\n")
    with pytest.raises(CheckpointError, match="not a learner checkpoint"):
        read_header(text)


def test_a_learner_without_resume_refuses_to_overwrite_an_unreadable_checkpoint(trained, tmp_path):
    """Issue 23: a truncated learner.ckpt was replaced by a run from step 0; now the learner refuses in one
    line and the file stays as it was."""
    from conftest import run_cli

    from common.rundir import RunDir

    cfg, agent = trained
    ckpt = RunDir(tmp_path).checkpoint
    save_checkpoint(ckpt, cfg, agent.state_dict(), {"step": 831})
    with ckpt.open("r+b") as f:
        f.truncate(ckpt.stat().st_size - 100)
    before = ckpt.read_bytes()
    sets = [a for s in (*TINY, "transport.listen=[tcp/127.0.0.1:0]") for a in ("--set", s)]
    done = run_cli("learner", "--run-dir", str(tmp_path), *sets, timeout=120)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr[-2000:]
    assert "is truncated" in lines[0] and "would overwrite it" in lines[0] and str(ckpt) in lines[0]
    assert ckpt.read_bytes() == before
