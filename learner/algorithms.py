"""The one map from ``agent.algorithm`` to its acting side, its trainable agent and its architecture hash.

The Q learners (SDQfD, DQfD, ADET, DQN, BC; ``learner.agent``) and the DDPG baseline (``learner.ddpg``) each
bring their own networks. Everything that must pick one by config (the actor, the inference and policy servers,
the learner service, checkpoints) asks here, so neither algorithm module imports the other's factory.
"""

from __future__ import annotations

from common.config import Config
from learner.agent import Agent, QActing
from learner.ddpg import DDPGActing, DDPGAgent, ddpg_arch
from learner.networks import qnet_arch

Acting = QActing | DDPGActing
Trainable = Agent | DDPGAgent


def arch_hash(cfg: Config) -> str:
    """The 16-hex-digit hash of the networks ``cfg`` builds (weights messages and checkpoints carry it)."""
    return ddpg_arch(cfg) if cfg.agent.algorithm == "ddpg" else qnet_arch(cfg)


def make_acting(cfg: Config, device: str | None = None, precision: str | None = None) -> Acting:
    """The acting networks of ``agent.algorithm``: the greedy chain, or DDPG's actor."""
    if cfg.agent.algorithm == "ddpg":
        return DDPGActing(cfg, device, precision)
    return QActing(cfg, device, precision)


def make_agent(cfg: Config, device: str | None = None, precision: str | None = None) -> Trainable:
    """The trainable agent of ``agent.algorithm``: a Q learner, or DDPG."""
    if cfg.agent.algorithm == "ddpg":
        return DDPGAgent(cfg, device, precision)
    return Agent(cfg, device, precision)
