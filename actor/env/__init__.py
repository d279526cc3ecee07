"""The simulated block-construction world: ``make(task, action_space, seed)`` → ``BlockEnv``."""

from actor.env.env import BlockEnv, make
from actor.env.tasks import TASK_NAMES

__all__ = ["BlockEnv", "TASK_NAMES", "make"]
