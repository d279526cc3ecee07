"""The transition schema: one field table drives the wire, the dataset, the replay table and the learner's
batch tensors, so a new field is one entry (here ``WireSpec(extra_fields=...)``) and round-trips through all
of them; the float16 policy and the bounds are the schema's."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from common.config import load_config
from common.dataset import DatasetWriter, make_header, read_dataset
from common.schema import FLOAT16_TOLERANCE, Field, WireSpec, half_if_close
from common.transition import Observation, Transition, TransitionBatch
from common.wire import WireError, decode_batch, decode_transition, encode_batch, encode_transition
from learner.batches import batch_arrays
from replay.storage import Table

BASE = WireSpec.from_config(load_config(None))
FORCE = Field("force", "float32", (2,), low=-50.0, high=50.0)  # a row field: wrist force at the step
DEPTH = Field("depth", "float32", (24, 24), frame=True, image=True, low=0.0, high=2.0)  # a frame image
SPEC = replace(BASE, extra_fields=(FORCE, DEPTH))


def _obs(rng: np.random.Generator, holding: bool) -> Observation:
    return Observation(
        rng.uniform(0, 0.2, SPEC.heightmap_shape).astype(np.float32),
        rng.uniform(0, 0.2, SPEC.in_hand_shape).astype(np.float32),
        holding,
        extra={"depth": rng.uniform(0, 1.5, (24, 24)).astype(np.float32)},
    )


def _episode(rng: np.random.Generator, steps: int) -> list[Transition]:
    obs = [_obs(rng, bool(i % 2)) for i in range(steps + 1)]
    return [
        Transition(
            obs[i],
            np.array([i, i + 1, i % 8]),
            float(i == steps - 1),
            i == steps - 1,
            obs[i + 1],
            steps - i,
            False,
            extra={"force": np.array([i, -i], np.float32)},
        )
        for i in range(steps)
    ]


def test_schema_lists_every_batch_name_once():
    assert BASE.schema.batch_names == (
        "heightmap",
        "next_heightmap",
        "in_hand",
        "next_in_hand",
        "holding",
        "next_holding",
        "action",
        "reward",
        "done",
        "step_left",
        "expert",
    )
    assert SPEC.schema.batch_names[-3:] == ("force", "depth", "next_depth")
    with pytest.raises(ValueError, match="duplicate"):
        _ = replace(BASE, extra_fields=(Field("reward", "float32"),)).schema


def test_an_extra_field_round_trips_through_wire_table_batch_dataset_and_tensors(tmp_path):
    rng = np.random.default_rng(0)
    episode = _episode(rng, 4)
    # wire: transition message
    data = [
        encode_transition(tr, actor="a", incarnation=1, episode=0, t=t, seq=t, schema=SPEC.schema)
        for t, tr in enumerate(episode)
    ]
    msgs = [decode_transition(d, SPEC, keep_half=True) for d in data]
    assert np.array_equal(msgs[2].transition.extra["force"], [2, -2])
    assert (
        np.abs(msgs[2].transition.next_obs.extra["depth"] - episode[2].next_obs.extra["depth"]).max() < 1e-3
    )
    with pytest.raises(WireError, match="unknown field"):
        decode_transition(data[0], BASE)  # a run without the field refuses it instead of carrying it
    # replay table: preallocated from the schema, frames shared along the episode
    table = Table("selfplay", SPEC, capacity=16, evict=True)
    for t, m in enumerate(msgs):
        table.add(m.transition, stream=("a", 1), episode=0, t=t)
    assert table.frames_live == 5 and table.nbytes() > Table("x", BASE, 16, True).nbytes()
    batch, ids, _ = table.gather(np.arange(4))
    assert np.array_equal(batch.force[:, 0], [0, 1, 2, 3]) and batch.depth.dtype == np.float16
    assert np.array_equal(batch.depth[1:], batch.next_depth[:-1])
    # wire: batch message
    meta = dict(ids=ids, table=np.ones(4), policy_version=np.zeros(4), phase="selfplay")
    reply = decode_batch(encode_batch(batch, **meta, schema=SPEC.schema), SPEC)
    assert np.array_equal(reply.batch.force, batch.force) and reply.batch.next_depth.dtype == np.float32
    # dataset: written and read back with the same schema
    header = make_header("2s", "xyt", {}, {})
    with DatasetWriter(tmp_path / "x.expert", header, spec=SPEC) as w:
        w.append(reply.batch)
    _, back = read_dataset(tmp_path / "x.expert", SPEC)
    assert np.array_equal(back.force, reply.batch.force)
    assert np.abs(back.depth - reply.batch.depth).max() < FLOAT16_TOLERANCE
    # learner: the batch tensors include the new field (its bounds were checked where the data entered)
    tensors = {k: torch.from_numpy(v) for k, v in batch_arrays(back, SPEC.schema).items()}
    assert tensors["force"].shape == (4, 2) and tensors["next_depth"].dtype == torch.float32
    with pytest.raises(ValueError, match=r"batch.force is missing"):
        batch_arrays(TransitionBatch(**{n: a for n, a in back.arrays.items() if n != "force"}), SPEC.schema)
    reply.batch.force[0, 0] = 99.0
    with pytest.raises(WireError, match=r"field 'force' = 99.0 is outside"):
        decode_batch(encode_batch(reply.batch, **meta, schema=SPEC.schema), SPEC)
    with pytest.raises(ValueError, match=r"arrays \['depth', 'force', 'next_depth'\] are not in the schema"):
        encode_batch(reply.batch, **meta)


def test_stack_uses_the_schema_dtypes():
    batch = TransitionBatch.stack(_episode(np.random.default_rng(1), 3), SPEC.schema)
    assert batch.reward.dtype == np.float32 and batch.action.dtype == np.int64 and batch.force.shape == (3, 2)
    assert set(batch.names) == set(SPEC.schema.batch_names)


def test_one_float16_policy():
    low = np.linspace(0.0, 0.25, 1000, dtype=np.float32)
    assert half_if_close(low).dtype == np.float16
    assert half_if_close(low + 0.25).dtype == np.float32  # float16 steps of 0.24 mm there
    assert half_if_close(np.array([1e6], np.float32)).dtype == np.float32  # inf in float16: never
    assert half_if_close(np.array([np.nan], np.float32)).dtype == np.float32


def test_bounds_follow_the_config():
    noisy = WireSpec.from_config(load_config(None, ["env.perlin_noise=0.02", "env.max_steps=50"]))
    assert noisy.height_range == pytest.approx((-0.07, 1.02)) and noisy.max_step_left == 50
    six = WireSpec.from_config(load_config(None, ["env.action_space=6dof"]))
    hand = six.schema.field("in_hand")
    assert (hand.low, hand.high) == (0.0, 24.0)  # voxel counts
    assert six.schema.field("action").high == tuple(s - 1 for s in six.action_sizes)
