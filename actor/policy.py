"""The actor's learned policy: the greedy chain of ``learner.agent`` holding the newest weights it was sent.

In the actor, a *policy* is how actions are chosen: ``learned`` (this class), ``random`` or ``expert``
(``POLICIES``); the networks this class runs are its ``chain``.

An actor acts on one observation at a time with a single torch thread (the host runs many actors side by
side), in the learner's precision setting (``learner.precision``; on a CPU with native bf16, bf16 autocast by
default: ~2.7× faster than fp32 for the compact net on one thread of such a Xeon). Weights arrive as
``common.wire`` weights messages; ``apply`` checks the checksum (in ``decode_weights``) and the
architecture hash before touching the networks, so a message from a learner configured differently is
refused with ``ArchitectureMismatch`` instead of loading garbage.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping

import numpy as np
import torch

from common.actions import ActionGrid
from common.config import Config
from common.errors import Asrse3Error
from common.transition import Observation
from common.wire import Weights, decode_weights
from learner.agent import ActResult
from learner.algorithms import make_acting

POLICIES = ("learned", "random", "expert")


class ArchitectureMismatch(Asrse3Error, ValueError):
    """A weights message (or checkpoint) was made for networks of another architecture."""


def epsilon_at(cfg: Config, run_episode: int) -> float:
    """ε of the run's self-play episode ``run_episode`` (all actors together, continued runs included:
    ``actor.schedule.RunEpisodes``): linear from ``actor.epsilon_start`` to ``epsilon_end`` over
    ``actor.epsilon_episodes`` episodes."""
    ac = cfg.actor
    if ac.epsilon_episodes <= 0:
        return ac.epsilon_end
    frac = min(1.0, run_episode / ac.epsilon_episodes)
    return ac.epsilon_start + frac * (ac.epsilon_end - ac.epsilon_start)


class LearnedPolicy:
    """Greedy chain (ε-greedy) with the newest weights; ``version`` is 0 until weights were applied.

    ``threads`` sets torch's intra-op threads for the whole process (None leaves it alone, for tests that
    share a process with other torch users). ``device``: where the chain runs (an actor: the CPU; the
    inference server, ``actor.inference``: its accelerator).
    """

    def __init__(self, cfg: Config, threads: int | None = 1, device: str = "cpu") -> None:
        if threads is not None:
            torch.set_num_threads(threads)
        self.cfg = cfg
        self.chain = make_acting(cfg, device=device)
        self.chain.nets.eval().requires_grad_(False)
        self.version = 0
        self.step = 0
        self.phase = ""  # the learner's phase of the weights held ("pretrain" / "selfplay"; "" before any)

    @property
    def arch(self) -> str:
        return self.chain.arch

    @property
    def grid(self) -> ActionGrid:
        return self.chain.grid

    @property
    def has_weights(self) -> bool:
        return self.version > 0

    def apply(self, data: bytes) -> bool:
        """Decode and apply a weights message; False when it is not newer than the weights held.

        Raises ``WireError`` on a corrupt message or checksum and ``ArchitectureMismatch`` on weights of
        another architecture; the networks are unchanged in both cases.
        """
        return self.apply_weights(decode_weights(data))

    def apply_weights(self, weights: Weights, force: bool = False) -> bool:
        """Apply decoded weights; a version not above the current one is skipped (a late ``weights/latest``
        reply must not roll back weights that arrived by broadcast in the meantime) unless ``force``: the
        learner's own answer replaces weights that were not its (``actor.weights``)."""
        if weights.arch != self.arch:
            raise ArchitectureMismatch(
                f"weights (version {weights.version}) are for architecture {weights.arch!r}, but this actor's "
                f"networks are {self.arch!r} (model {self.cfg.model.architecture}/{self.cfg.model.size}, "
                f"width {self.cfg.model.width}, action space {self.cfg.env.action_space}): the learner and "
                "the actor must run with the same model and env config"
            )
        if weights.version <= self.version and not force:
            return False
        self.load_state(weights.tensors, weights.version, weights.step)
        self.phase = weights.phase
        return True

    def load_state(
        self, tensors: Mapping[str, np.ndarray | torch.Tensor], version: int, step: int = 0
    ) -> None:
        """Load network tensors (e.g. a checkpoint's online nets) as weights ``version``."""
        try:
            with warnings.catch_warnings():
                # decoded arrays are read-only views of the message; load_state_dict only copies from them
                warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
                self.chain.load_weights(tensors)
        except ValueError as exc:
            raise ArchitectureMismatch(str(exc)) from exc
        self.version, self.step = int(version), int(step)

    def act(
        self, obs: Observation, epsilon: float = 0.0, rng: np.random.Generator | None = None
    ) -> ActResult:
        """The greedy chain's action for one observation (batch of one), ε-random with probability ε."""
        return self.chain.act(obs, epsilon, rng)
