"""``asrse3 pretrain`` on real 2s expert data from ``asrse3 expert``: bit-for-bit resume, and learning.

One module fixture generates 200 expert episodes (400 transitions: a pick and a place each) with the real
deconstruction expert; the first 150 episodes train, the last 50 are held out.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import start_cli

from common.config import load_config
from common.dataset import DatasetWriter, read_dataset
from learner.agent import Agent, evaluate_chain
from learner.batches import ExpertBatches, gather
from learner.checkpoint import load_checkpoint, read_checkpoint
from learner.optim import autocast
from learner.pretrain import pretrain

TRAIN_ROWS, HELD_OUT_ROWS = 300, 100
RESUME_SET = [
    "model.width=0.0625",
    "learner.batch_size=4",
    "learner.threads=1",
    "learner.checkpoint_seconds=0",
]
RESUME_STEPS = 8


def _overrides(values: list[str]) -> list[str]:
    return [arg for v in values for arg in ("--set", v)]


@pytest.fixture(scope="module")
def expert(tmp_path_factory) -> dict:
    folder = tmp_path_factory.mktemp("expert")
    full = folder / "all.ds"
    proc = start_cli(
        "expert", "--task", "2s", "--transitions", str(TRAIN_ROWS + HELD_OUT_ROWS), "--seed", "0",
        "--out", str(full), "--json",
    )  # fmt: skip
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    header, data = read_dataset(full)
    assert len(data) == TRAIN_ROWS + HELD_OUT_ROWS and data.expert.all()
    train = folder / "train.ds"
    with DatasetWriter(train, {k: v for k, v in header.items() if k != "counts"}) as w:
        w.append(data.index(slice(0, TRAIN_ROWS)))
    return {"train": train, "held_out": data.index(slice(TRAIN_ROWS, None)), "all": data}


def _params(path: Path) -> dict:
    return read_checkpoint(path).agent


def _assert_identical(a: dict, b: dict) -> None:
    assert a["step"] == b["step"]
    for part in ("nets", "target"):
        for key in a[part]:
            assert torch.equal(a[part][key], b[part][key]), f"{part}.{key} differs"
    for oa, ob in zip(a["optimizers"], b["optimizers"], strict=True):
        for pid, state in oa["state"].items():
            for key, value in state.items():
                assert torch.equal(value, ob["state"][pid][key]), f"Adam {pid}.{key} differs"


def test_resume_after_sigterm_is_bit_for_bit(expert, tmp_path):
    common = ["pretrain", "--expert", str(expert["train"]), *_overrides(RESUME_SET), "--json"]
    straight = tmp_path / "straight.ckpt"
    first = start_cli(*common, "--steps", str(RESUME_STEPS), "--out", str(straight))

    split = tmp_path / "split.ckpt"
    interrupted = start_cli(*common, "--steps", str(RESUME_STEPS), "--out", str(split))
    deadline = time.monotonic() + 120
    while not split.exists():  # checkpoint_seconds=0: a checkpoint after every step
        assert interrupted.poll() is None and time.monotonic() < deadline, interrupted.stderr.read()
        time.sleep(0.01)
    interrupted.send_signal(signal.SIGTERM)
    out, err = interrupted.communicate(timeout=120)
    assert interrupted.returncode == 130, err
    stopped = json.loads(out.strip().splitlines()[-1])
    assert stopped["interrupted"] and 1 <= stopped["step"] < RESUME_STEPS
    assert _params(split)["step"] == stopped["step"]

    resumed = start_cli(*common, "--steps", str(RESUME_STEPS), "--out", str(split), "--resume")
    out, err = resumed.communicate(timeout=180)
    assert resumed.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["step"] == RESUME_STEPS and summary["steps_run"] == RESUME_STEPS - stopped["step"]
    assert "pretrain " in err and "steps/s" in err and "ETA" in err  # the progress line

    out, err = first.communicate(timeout=180)
    assert first.returncode == 0, err
    _assert_identical(_params(straight), _params(split))


def test_resume_refuses_another_architecture(expert, tmp_path):
    cfg = load_config(None, RESUME_SET)
    ckpt = tmp_path / "a.ckpt"
    pretrain(cfg, expert["train"], 1, ckpt, progress=False)
    proc = start_cli(
        "pretrain", "--expert", str(expert["train"]), *_overrides([*RESUME_SET, "model.width=0.125"]),
        "--steps", "2", "--out", str(ckpt), "--resume",
    )  # fmt: skip
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2
    assert f"checkpoint '{ckpt}' is for arch" in err and "width=0.0625" in err and "width=0.125" in err


def test_expert_batches_are_a_pure_function_of_seed_and_step(expert):
    data = expert["all"]
    a, b = ExpertBatches(data, 16, seed=3), ExpertBatches(data, 16, seed=3)
    assert np.array_equal(a.indices(41), b.indices(41))
    assert not np.array_equal(a.indices(41), a.indices(42))
    assert not np.array_equal(a.indices(41), ExpertBatches(data, 16, seed=4).indices(41))
    drawn = np.concatenate([a.indices(k) for k in range(200)])
    assert drawn.min() == 0 and drawn.max() == len(data) - 1  # uniform over the whole table


# -- learning ------------------------------------------------------------------------------------------------
# width 0.25, not 0.125: at 0.125 the last U-Net block has 4 channels and with some seeds all of them die
# (ReLU), leaving a constant q1 map; lr 0.001 (20× the default) so that 200 steps suffice.
LEARN_SET = ["model.width=0.25", "learner.batch_size=8", "learner.lr=0.001", "learner.threads=1"]
LEARN_STEPS = 200
PLACE_NEAR_MIN = 0.8  # held-out place states whose q1 argmax is within 1 px of the expert pixel
PLACE_EXACT_MIN = 0.1  # ... exactly the expert pixel (ranked first of 8100)
NEAR_MIN = 0.6  # held-out states (picks and places) whose q1 argmax lies within NEAR_PX of the expert pixel
NEAR_PX = 3


@torch.no_grad()
def q1_scores(agent: Agent, batch) -> dict[str, float]:
    """Teacher-forced q1 argmax vs the expert pixel on held-out states (the selected pick/place head)."""
    batch = gather(batch, np.arange(len(batch)))
    t = agent._batch_tensors(batch)
    with autocast(agent.device, agent.amp):
        q1 = evaluate_chain(agent.nets, agent.encoder, t["hm"], t["ih"], t["g"], t["action"])[0]
    top = q1.float().argmax(dim=1).numpy()
    px, py = np.divmod(top, agent.grid.size)
    distance = np.maximum(np.abs(px - batch.action[:, 0]), np.abs(py - batch.action[:, 1]))
    place = batch.holding
    return {
        "place_exact": float((distance[place] == 0).mean()),
        "place_near": float((distance[place] <= 1).mean()),
        "pick_near": float((distance[~place] <= NEAR_PX).mean()),
        "near": float((distance <= NEAR_PX).mean()),
    }


def test_pretraining_learns_the_expert_pixel(expert, tmp_path):
    """Measured here (seeds 0–2, 200 steps): place_near 0.99–1.0, place_exact 0.40–0.66, near 0.75–0.80.
    By chance (a uniform pixel) P(within 1 px) = 9/8100, P(exact) = 1/8100, P(within 3 px) = 49/8100, so
    with 50 held-out places P(≥ 40 near) ≈ 1e-108 and P(≥ 5 exact) ≈ 1e-13, and P(≥ 60 of 100 within 3 px)
    ≈ 1e-100. The untrained network (same seed) is checked to score low too, so the pass comes from
    training, not from a lucky init or a "highest pixel" bias. Picks are ambiguous (either block is right),
    so only the 3 px window score counts them."""
    cfg = load_config(None, LEARN_SET)
    held_out = expert["held_out"]
    torch.manual_seed(cfg.run.seed)
    before = q1_scores(Agent(cfg), held_out)
    ckpt = tmp_path / "learn.ckpt"
    summary = pretrain(cfg, expert["train"], LEARN_STEPS, ckpt, progress=False)
    assert summary["step"] == LEARN_STEPS and not summary["interrupted"]
    agent = Agent(cfg)
    agent.load_state_dict(load_checkpoint(ckpt, cfg).agent)
    after = q1_scores(agent, held_out)
    print(f"held-out q1 before {before}, after {after}, {summary['steps_per_s']:.2f} steps/s")
    assert before["place_near"] < 0.2 and before["near"] < 0.4, before
    assert after["place_near"] >= PLACE_NEAR_MIN, after
    assert after["place_exact"] >= PLACE_EXACT_MIN, after
    assert after["near"] >= NEAR_MIN, after
