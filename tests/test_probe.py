"""The learner's probe (``learner.probe``): a fixed expert state whose current Q-maps a real agent logs into a
real .rrd every ``viz.probe_every`` steps, read back with ``rerun rrd print``."""

from __future__ import annotations

import numpy as np
from test_viz import recording_chunks

from common.actions import grid_from_config
from common.config import load_config
from common.dataset import DatasetWriter, make_header
from common.schema import default_schema
from common.transition import TransitionBatch
from common.viz import Viz
from common.wire import EXPERT_TABLE, SELFPLAY_TABLE, BatchMessage
from learner.algorithms import make_agent
from learner.probe import Probe


def _batch(rows: int, first_action: list[int]) -> TransitionBatch:
    arrays = default_schema().empty(rows)
    rng = np.random.default_rng(0)
    arrays["heightmap"][:] = rng.random(arrays["heightmap"].shape) * 0.05
    arrays["action"][:] = [40, 50, 3]
    arrays["action"][0] = first_action
    return TransitionBatch(**arrays)


def _reply(batch: TransitionBatch, tables: list[int]) -> BatchMessage:
    n = len(tables)
    return BatchMessage(batch, np.arange(n), np.array(tables), np.zeros(n, np.int64), "pretrain")


def _cfg(tmp_path, *sets: str):  # noqa: ANN202 - a Config
    cfg = load_config(None, ["model.width=0.125", "viz.probe_every=2", *sets])
    cfg.viz.enabled, cfg.viz.save = True, str(tmp_path / "rec" / "r.rrd")
    return cfg


def test_probe_logs_the_datasets_first_state_every_n_steps(tmp_path):
    path = tmp_path / "e.expert"
    with DatasetWriter(path, make_header("2s", "xyt", {}, {})) as w:
        w.append(_batch(3, [7, 8, 5]))
    cfg = _cfg(tmp_path, f"replay.expert_path={path}")
    agent = make_agent(cfg)
    viz = Viz(cfg.viz, "r", "learner", grid=grid_from_config(cfg.env))
    probe = Probe(cfg, agent, viz)
    assert probe.state is not None and list(probe.state["action"]) == [7, 8, 5]
    reply = _reply(_batch(2, [1, 2, 3]), [SELFPLAY_TABLE, EXPERT_TABLE])
    for step in range(1, 6):  # logs at steps 2 and 4
        probe(step, reply)
    assert list(probe.state["action"]) == [7, 8, 5]  # the dataset's, not the batch's
    viz.close()
    chunks = recording_chunks(tmp_path / "rec" / "r.learner-0.rrd")
    for entity in ("heightmap", "q1", "q1/labels", "levels", "levels/labels", "summary"):
        rows, timelines = chunks[f"/learner/probe/{entity}"]
        assert rows == 2 and timelines == {"wall_time", "learner_step"}, (entity, rows, timelines)


def test_probe_without_the_file_takes_the_first_expert_row_and_is_off_for_ddpg(tmp_path):
    cfg = _cfg(tmp_path)
    probe = Probe(cfg, make_agent(cfg), Viz(cfg.viz, "r", "learner", grid=grid_from_config(cfg.env)))
    assert probe.state is None
    probe(1, _reply(_batch(2, [1, 2, 3]), [SELFPLAY_TABLE, SELFPLAY_TABLE]))
    assert probe.state is None  # no expert row yet
    batch = _batch(3, [1, 2, 3])
    batch.action[1] = [9, 9, 1]
    probe(2, _reply(batch, [SELFPLAY_TABLE, EXPERT_TABLE, EXPERT_TABLE]))
    assert list(probe.state["action"]) == [9, 9, 1]
    probe.viz.close()
    ddpg = _cfg(tmp_path, "agent.algorithm=ddpg")
    assert not Probe(ddpg, make_agent(ddpg), Viz(ddpg.viz, "r", "learner")).on
