"""The learner's probe: one fixed expert state whose Q-maps the learner shows in Rerun as it trains.

While the learner pretrains, the actors wait and their panels stay empty; the probe shows the learning
itself. Every ``viz.probe_every`` learner steps (pretraining and self-play alike) the current networks run
the greedy chain on the probe state, and ``common.viz.Viz.log_probe`` logs its q1 map with the expert's
pixel and the greedy one, and the q2.. charts with the expert's bins and the greedy ones (``learner/probe/*``).

The state is the first transition of the expert dataset (``replay.expert_path``) when the file is on this
host, so the same state across restarts; else the first expert row of the first batch the learner is sent
(a cluster's learner need not see the replay's file). Only Q learners have Q-maps: DDPG logs no probe.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.config import Config
from common.dataset import iter_dataset
from common.transition import Observation, TransitionBatch
from common.viz import Viz
from common.wire import EXPERT_TABLE, BatchMessage
from learner.agent import QActing


def first_transition(path: str | Path) -> dict[str, np.ndarray] | None:
    """Row 0 of the expert dataset's first chunk (heightmap, in_hand, holding, action), or None if empty."""
    for _, chunk in iter_dataset(path):
        return _row(chunk, 0)
    return None


def _row(batch: TransitionBatch, i: int) -> dict[str, np.ndarray]:
    names = ("heightmap", "in_hand", "holding", "action")
    return {n: np.asarray(getattr(batch, n)[i]) for n in names}


class Probe:
    """Logs the probe state's Q-maps every ``viz.probe_every`` steps; a no-op without Rerun or Q-maps."""

    def __init__(self, cfg: Config, agent: object, viz: Viz) -> None:
        self.every, self.agent, self.viz = cfg.viz.probe_every, agent, viz
        self.on = viz.enabled and self.every > 0 and isinstance(agent, QActing)
        path = cfg.replay.expert_path
        self.state = first_transition(path) if self.on and path and Path(path).is_file() else None

    def __call__(self, step: int, reply: BatchMessage) -> None:
        """After train step ``step`` on ``reply``: take the probe state if none yet, log when due."""
        if not self.on:
            return
        if self.state is None:
            rows = np.flatnonzero(reply.table == EXPERT_TABLE)
            if not len(rows):
                return
            self.state = _row(reply.batch, int(rows[0]))
        if step % self.every:
            return
        s = self.state
        obs = Observation(s["heightmap"], s["in_hand"], bool(s["holding"]))
        result = self.agent.act(obs)
        q_values = [q[0] for q in result.q_values]
        self.viz.log_probe(s["heightmap"], q_values, result.actions[0], s["action"], step)
