"""Replay tables: frame dedupe, float16 storage, FIFO eviction, mixing, and the samples-per-insert limiter."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import episode

from common.config import ConfigError, load_config
from common.transition import Transition, TransitionBatch
from common.wire import WireSpec
from replay.ratelimit import RateLimiter
from replay.storage import EXPERT, SELFPLAY, ReplayStorage, Table

SPEC = WireSpec.from_config(load_config(None))


def test_episode_stores_one_frame_per_step_and_reads_back():
    table = Table("selfplay", SPEC, 100, evict=True)
    eps = episode(np.random.default_rng(0), 5)
    for t, tr in enumerate(eps):
        table.add(tr, stream=("a", 0), episode=0, t=t)
    assert table.size == 5 and table.frames_live == 6
    batch, ids, _ = table.gather(np.arange(5))
    assert ids.tolist() == [0, 1, 2, 3, 4]
    for i, tr in enumerate(eps):
        assert np.abs(batch.heightmap[i].astype(np.float32) - tr.obs.heightmap).max() < 1e-4
        assert np.abs(batch.next_in_hand[i].astype(np.float32) - tr.next_obs.in_hand).max() < 1e-4
        assert batch.holding[i] == tr.obs.holding and batch.next_holding[i] == tr.next_obs.holding
    assert batch.heightmap.dtype == np.float16
    assert batch.done.tolist() == [False] * 4 + [True] and batch.action[:, 0].tolist() == [0, 1, 2, 3, 4]


def test_interleaved_actors_still_share_frames():
    rng = np.random.default_rng(1)
    table = Table("selfplay", SPEC, 100, evict=True)
    a, b = episode(rng, 4), episode(rng, 4)
    for t in range(4):
        table.add(a[t], stream=("a", 0), episode=3, t=t)
        table.add(b[t], stream=("b", 0), episode=3, t=t)
    assert table.size == 8 and table.frames_live == 10
    batch, _, _ = table.gather(np.arange(8))
    assert np.allclose(batch.heightmap[2], a[1].obs.heightmap, atol=1e-4)
    assert np.allclose(batch.heightmap[3], b[1].obs.heightmap, atol=1e-4)


def test_gap_in_episode_stores_a_fresh_frame():
    table = Table("selfplay", SPEC, 100, evict=True)
    eps = episode(np.random.default_rng(2), 4)
    table.add(eps[0], stream=("a", 0), episode=0, t=0)
    table.add(eps[2], stream=("a", 0), episode=0, t=2)  # step 1 missing: its obs cannot be shared
    assert table.frames_live == 4
    batch, _, _ = table.gather(np.arange(2))
    assert np.allclose(batch.heightmap[1], eps[2].obs.heightmap, atol=1e-4)


def test_fifo_evicts_oldest_and_frees_frames():
    rng = np.random.default_rng(3)
    table = Table("selfplay", SPEC, 10, evict=True)
    for e in range(5):
        for t, tr in enumerate(episode(rng, 5)):
            table.add(tr, stream=("a", 0), episode=e, t=t)
    assert table.size == 10 and table.head == 25
    _, ids, _ = table.gather(np.arange(10))
    assert ids.tolist() == list(range(15, 25))
    assert table.frames_live == 12  # two whole episodes of 5 steps, 6 frames each


def test_new_incarnation_releases_pending_frame():
    table = Table("selfplay", SPEC, 10, evict=True)
    table.add(episode(np.random.default_rng(4), 3)[0], stream=("a", 0), episode=0, t=0)
    assert table.frames_live == 2
    table.end_streams("a", keep_incarnation=1)
    for _ in range(10):
        table.add(episode(np.random.default_rng(5), 1)[0], stream=("a", 1), episode=0, t=0)
    assert table.frames_live == 20


def test_expert_table_grows_and_dataset_rows_share_frames():
    rng = np.random.default_rng(6)
    table = Table("expert", SPEC, 4, evict=False)
    trs = episode(rng, 5, expert=True) + episode(rng, 5, expert=True)
    table.add_batch(TransitionBatch.stack(trs))
    assert table.size == 10 and table.capacity >= 10 and table.frames_live == 12
    batch, _, _ = table.gather(np.arange(10))
    assert np.allclose(batch.next_heightmap[7], trs[7].next_obs.heightmap, atol=1e-4)
    assert batch.expert.all()


def filled(n_expert: int, n_self: int) -> ReplayStorage:
    rng = np.random.default_rng(7)
    storage = ReplayStorage(SPEC, 1000, expert_fraction=0.5)
    for i in range(n_expert):
        storage.add(episode(rng, 1, expert=True)[0], actor="e", incarnation=0, episode=i, t=0)
    for i in range(n_self):
        storage.add(episode(rng, 1)[0], actor="s", incarnation=0, episode=i, t=0)
    return storage


def test_mixing_16_16_once_both_tables_hold_16():
    s = filled(20, 20).sample(32, "selfplay", np.random.default_rng(0))
    assert (s.table == EXPERT).sum() == 16 and (s.table == SELFPLAY).sum() == 16
    assert np.array_equal(s.batch.expert, s.table == EXPERT)


def test_uniform_before_both_tables_hold_16():
    rng = np.random.default_rng(0)
    storage = filled(90, 10)
    counts = [(storage.sample(32, "selfplay", rng).table == SELFPLAY).sum() for _ in range(200)]
    assert 2.5 < np.mean(counts) < 3.9  # uniform over 100 rows: 3.2 self-play rows per batch


def test_pretrain_is_expert_only_and_empty_tables_give_none():
    s = filled(5, 50).sample(32, "pretrain", np.random.default_rng(0))
    assert (s.table == EXPERT).all() and len(s.batch) == 32
    assert filled(0, 50).sample(32, "pretrain", np.random.default_rng(0)) is None
    assert filled(0, 0).sample(32, "selfplay", np.random.default_rng(0)) is None


def test_rate_limiter_holds_learner_to_samples_per_insert():
    lim = RateLimiter(min_size=32, samples_per_insert=6.4, error=2.0)
    assert "min_size" in lim.check(32, "selfplay", size=10)
    assert lim.check(32, "pretrain", size=100) is None
    assert "samples per insert" in lim.check(32, "selfplay", size=100)  # no self-play inserts yet
    lim.insert(10)
    served = 0
    while lim.check(32, "selfplay", size=100) is None:
        lim.sampled(32, "selfplay")
        served += 32
    assert served == 64 and lim.samples <= 8.4 * 10
    lim.insert(5)
    assert lim.check(32, "selfplay", size=100) is None
    lim.restore(1000)
    assert lim.ratio == pytest.approx(6.4)
    with pytest.raises(ValueError, match="min_size"):
        RateLimiter(min_size=0, samples_per_insert=6.4, error=2.0)


def write_dataset(path, action_space: str, trs: list[Transition]) -> None:
    from common.dataset import DatasetWriter, make_header

    with DatasetWriter(path, make_header("2s", action_space, {}, {})) as w:
        w.append(TransitionBatch.stack(trs[:6]))
        w.append(TransitionBatch.stack(trs[6:]))


def test_service_loads_expert_dataset_and_refuses_a_mismatched_one(tmp_path):
    from replay.service import ReplayService

    rng = np.random.default_rng(8)
    trs = [tr for _ in range(3) for tr in episode(rng, 4, expert=True)]
    write_dataset(tmp_path / "expert.ds", "xyt", trs)
    cfg = load_config(None, [f"replay.storage_dir={tmp_path / 'replay'}"])
    service = ReplayService(cfg, session=None, expert_path=str(tmp_path / "expert.ds"))
    assert service.storage.sizes() == {"expert": 12, "selfplay": 0}
    assert service.storage.expert.frames_live <= 16  # 3 episodes of 4 steps share frames (+1 per chunk edge)
    s = service.storage.sample(32, "pretrain", np.random.default_rng(0))
    assert s.batch.expert.all() and (s.table == EXPERT).all()
    service.close()  # its Zenoh session and segment logs
    cfg6 = load_config(None, ["env.action_space=6dof", f"replay.storage_dir={tmp_path / 'r6'}"])
    with pytest.raises(ValueError, match="action_space is 'xyt', this run needs '6dof'"):
        ReplayService(cfg6, session=None, expert_path=str(tmp_path / "expert.ds"))


def _played(task: str, seed: int, actions) -> list[Transition]:
    """The self-play transitions of ``actions`` (functions of the env giving grid indices) in a real episode."""
    from actor.env.env import make

    env = make(task, seed=seed, config=load_config(None, [f"env.task={task}"]).env)
    try:
        obs, out = env.reset(), []
        for i, action in enumerate(actions):
            a = action(env)
            nxt, reward, done, _ = env.step(a)
            out.append(Transition(obs, np.asarray(a), reward, done, nxt, len(actions) - i, False))
            obs = nxt
    finally:
        env.close()
    return out


def test_stalled_rows_are_the_moves_that_changed_nothing_in_pybullet():
    from actor.env.expert import pick_action

    corner = lambda env: np.array([2, 2, 0])  # noqa: E731 - the 4s scatter keeps this corner empty
    first: dict = {}
    same = lambda env: first.setdefault("a", pick_action(env, 0))  # noqa: E731
    cube = lambda i: lambda env: pick_action(env, i)  # noqa: E731
    played = {
        "empty grasp": _played("4s", 3, [corner]),
        "put back where picked": _played("4s", 3, [same, same]),
        "stack": _played("4s", 3, [cube(0), cube(1)]),
    }
    table = Table("selfplay", SPEC, 100, evict=True)
    for e, steps in enumerate(played.values()):
        for t, tr in enumerate(steps):
            table.add(tr, stream=("a", 0), episode=e, t=t)
    assert table.stalled(np.arange(table.size)).tolist() == [True, True, True, False, False]
    # no episode ended, so every mark above came from the scene, not from the failed-episode rule
    assert not any(tr.done for steps in played.values() for tr in steps)


def test_a_failed_last_step_is_stalled_and_a_success_is_not():
    table = Table("selfplay", SPEC, 100, evict=True)
    steps = episode(np.random.default_rng(4), 3)
    failed = [*steps[:2], dataclasses.replace(steps[2], reward=0.0)]
    for e, eps in enumerate((steps, failed)):
        for t, tr in enumerate(eps):
            table.add(tr, stream=("a", 0), episode=e, t=t)
    assert table.stalled(np.arange(6)).tolist() == [False, False, False, False, False, True]


@pytest.mark.parametrize("weight", [1.0, 8.0])
def test_stalled_priority_draws_stalled_rows_by_their_weight(weight):
    storage = ReplayStorage(SPEC, 1000, expert_fraction=0.5, stalled_priority=weight)
    rng = np.random.default_rng(5)
    for e in range(40):  # 40 episodes of 4 steps, 10 of them failed: 10 stalled rows of 160
        steps = episode(rng, 4)
        if e % 4 == 0:
            steps[-1] = dataclasses.replace(steps[-1], reward=0.0)
        for t, tr in enumerate(steps):
            storage.add(tr, actor="a", incarnation=0, episode=e, t=t)
    storage.add_expert_batches([TransitionBatch.stack(episode(rng, 32, expert=True))])
    assert storage.stalled_share() == 10 / 160  # the replay's stats report it (expert rows are never stalled)
    drawn = [storage.sample(32, "selfplay", rng) for _ in range(400)]
    self_ids = np.concatenate([s.ids[s.table == SELFPLAY] for s in drawn])
    share = float(storage.selfplay.stalled(self_ids).mean())
    expected = 10 * weight / (10 * weight + 150)
    assert abs(share - expected) < 0.03, (share, expected)
    assert all((s.table == EXPERT).sum() == 16 for s in drawn)  # the expert share is unchanged


def test_stalled_priority_is_validated():
    with pytest.raises(ConfigError, match="replay.stalled_priority"):
        load_config(None, ["replay.stalled_priority=0"])
    with pytest.raises(ValueError, match="stalled_priority"):
        ReplayStorage(SPEC, 10, 0.5, stalled_priority=float("nan"))
