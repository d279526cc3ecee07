"""Greedy evaluation of a checkpoint (docs/method.md §5 "separate greedy evaluation"), for ``asrse3 eval``.

    result = evaluate(None, "runs/x/checkpoints/latest.ckpt", task="4h1", episodes=1000, workers=2, seed=0)
    result["success_rate"], result["ci95"], result["mean_length"], result["failures"]

Episode k runs in a fresh env seeded from (seed, k) with ε = 0, so the result depends only on the
arguments, not on the number of workers. Workers are spawned processes that load the checkpoint themselves
(one torch thread each); ``workers=1`` runs in this process, also on one torch thread (restored after). The success interval is Wilson's score
interval at 95 %, which stays inside [0, 1] and is sensible at rates near 0 or 1, unlike the normal one.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import torch

from actor.env.tasks import get_task
from actor.policy import ArchitectureMismatch, LearnedPolicy
from actor.step_judge import Structure, structure
from common.config import Config, config_from_dict
from common.errors import UsageError
from learner.algorithms import arch_hash
from learner.checkpoint import describe_net, read_checkpoint, read_header

Z95 = 1.959963984540054
STEP_CAP = "step cap"
_EVAL_STREAM = 0xE7A1  # keeps evaluation scenes apart from other (seed, k) derived streams


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial rate; (0, 1) when n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def eval_seed(seed: int, episode: int) -> int:
    """The env seed of evaluation episode ``episode``."""
    return int(np.random.SeedSequence([seed, episode, _EVAL_STREAM]).generate_state(1)[0])


def read_policy_state(path: str | Path) -> tuple[Config, dict[str, torch.Tensor], dict[str, Any]]:
    """(config, online network tensors, counters) of a learner checkpoint (``learner.checkpoint`` format,
    verified); ``CheckpointError`` (a ValueError) names the file and the problem."""
    ckpt = read_checkpoint(path)
    counters = {"step": int(ckpt.agent.get("step", 0))} | dict(ckpt.counters)
    return config_from_dict(ckpt.config), ckpt.agent["nets"], counters


# Step events (``StepEvents``) and the failure classes built from them; FAILURE_CLASSES is the precedence.
EVENTS = ("knocked_over", "no_change", "empty_grasp")
FAILURE_CLASSES = ("invalid", *EVENTS, "step_cap")
NO_CHANGE_MOVE = 0.01  # m, a pick and place that moved no object further than this changed nothing


def failure_class(invalid_reason: str | None, events: dict[str, int]) -> str:
    """The primary class of a failed episode: the first of ``FAILURE_CLASSES`` that holds. ``invalid``: the
    env ended it (its reason is counted apart); else the first step event that occurred in it, in
    ``EVENTS`` order (a toppled structure undoes most, a put-back pair wastes two steps, an empty grasp
    one); else ``step_cap``: it ran out of steps without any of them."""
    if invalid_reason:
        return "invalid"
    return next((e for e in EVENTS if events.get(e)), "step_cap")


class StepEvents:
    """Counts the step events of one episode from the env's own state (object poses, contacts, the grasp):

    - ``empty_grasp``: a pick after which nothing is held;
    - ``no_change``: a place that leaves every object within ``NO_CHANGE_MOVE`` of where it was before the
      pick that took it (the pair changed nothing: a cube put back where it was picked);
    - ``knocked_over``: an object other than the one handled stopped resting on another (the structure
      lost a level: pushed, knocked or dragged down).

    Call ``before_step`` and ``after_step(info)`` around every ``env.step``."""

    def __init__(self, env: Any, separation: float) -> None:
        self.env, self.separation = env, separation
        self.counts: Counter[str] = Counter()
        self._before: Structure | None = None
        self._held: Any = None
        self._pick_start: np.ndarray | None = None

    def _positions(self) -> np.ndarray:
        return np.array([pos for pos, _ in self.env.object_poses()])

    def before_step(self) -> None:
        self._before = structure(self.env, self.separation)
        self._held = self.env.holding
        if self._held is None:
            self._pick_start = self._positions()

    def after_step(self, info: dict[str, Any]) -> None:
        env, handled = self.env, self._held if info["primitive"] == "place" else self.env.holding
        if info["primitive"] == "pick" and env.holding is None:
            self.counts["empty_grasp"] += 1
        elif info["primitive"] == "place" and self._pick_start is not None:
            moved = np.linalg.norm(self._positions() - self._pick_start, axis=1)
            if moved.max() < NO_CHANGE_MOVE:
                self.counts["no_change"] += 1
        keep = {i for i, o in enumerate(env.objects) if o is handled}
        if (
            self._before is not None
            and self._before.stacked() - structure(env, self.separation).stacked() - keep
        ):
            self.counts["knocked_over"] += 1


def run_episode(policy: LearnedPolicy, cfg: Config, episode_seed: int) -> dict[str, Any]:
    """One greedy construction episode: success, length (steps), the env's failure reason (None on success),
    the counts of each step event (``EVENTS``) and the primary failure class (``failure_class``)."""
    from actor.env.env import make

    env = make(cfg.env.task, cfg.env.action_space, seed=episode_seed, config=cfg.env)
    try:
        obs, done, info = env.reset(), False, {}
        watch = StepEvents(env, cfg.expert.separation)
        while not done:
            action = policy.act(obs).actions[0]
            watch.before_step()
            obs, _, done, info = env.step(action)
            watch.after_step(info)
        steps = env.steps
    finally:
        env.close()
    success = bool(info.get("success"))
    reason = None if success else (info.get("invalid_reason") or STEP_CAP)
    events = dict(watch.counts)
    return {
        "success": success,
        "length": steps,
        "reason": reason,
        "events": events,
        "class": None if success else failure_class(info.get("invalid_reason"), events),
    }


def _policy(cfg: Config, checkpoint: str, threads: int | None) -> LearnedPolicy:
    _, tensors, counters = read_policy_state(checkpoint)
    policy = LearnedPolicy(cfg, threads=threads)
    policy.load_state(tensors, version=int(counters.get("version", 0)), step=int(counters["step"]))
    return policy


_WORKER: dict[str, Any] = {}


def _init_worker(cfg_dict: dict[str, Any], checkpoint: str) -> None:
    cfg = config_from_dict(cfg_dict)
    _WORKER["cfg"] = cfg
    _WORKER["policy"] = _policy(cfg, checkpoint, threads=1)


def _worker_episode(job: tuple[int, int]) -> tuple[int, dict[str, Any]]:
    k, env_seed = job
    return k, run_episode(_WORKER["policy"], _WORKER["cfg"], env_seed)


def evaluate(
    cfg: Config | None,
    checkpoint_path: str | Path,
    task: str | None = None,
    episodes: int = 100,
    workers: int = 1,
    seed: int = 0,
) -> dict[str, Any]:
    """Greedy success rate of a checkpoint on ``task`` (default: the config's), with a 95 % Wilson interval,
    mean episode length and the failure reasons counted. ``cfg`` None uses the checkpoint's own config."""
    if episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {episodes}")
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    checkpoint = str(checkpoint_path)
    header = read_header(checkpoint)
    cfg = cfg or config_from_dict(header.config)
    if task is not None:
        get_task(task)
        cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, task=task))
    if arch_hash(cfg) != header.arch:
        raise ArchitectureMismatch(
            f"checkpoint '{checkpoint}' holds architecture {header.arch!r} ({describe_net(header.net)}), the "
            f"eval config builds {arch_hash(cfg)!r}: evaluate with the checkpoint's model and env.action_space"
        )
    jobs = [(k, eval_seed(seed, k)) for k in range(episodes)]
    start = time.monotonic()
    if workers == 1:
        threads = torch.get_num_threads()
        try:
            policy = _policy(cfg, checkpoint, threads=1)
            results = [run_episode(policy, cfg, s) for _, s in jobs]
        finally:
            torch.set_num_threads(threads)
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, episodes), _init_worker, (cfg.to_dict(), checkpoint)) as pool:
            results = [r for _, r in sorted(pool.imap_unordered(_worker_episode, jobs))]
    seconds = time.monotonic() - start
    successes = sum(r["success"] for r in results)
    lengths = np.array([r["length"] for r in results], dtype=np.float64)
    lo, hi = wilson_interval(successes, episodes)
    return {
        "checkpoint": checkpoint,
        "step": int(header.counters.get("step", 0)),
        "task": cfg.env.task,
        "action_space": cfg.env.action_space,
        "episodes": episodes,
        "successes": successes,
        "success_rate": successes / episodes,
        "ci95": [lo, hi],
        "mean_length": float(lengths.mean()),
        "failures": dict(Counter(r["reason"] for r in results if r["reason"] is not None)),
        **diagnostics(results, cfg.env.max_steps or get_task(cfg.env.task).max_steps),
        "seed": seed,
        "workers": workers,
        "seconds": seconds,
        "steps_per_s": float(lengths.sum() / max(seconds, 1e-9)),
    }


def diagnostics(results: list[dict[str, Any]], max_steps: int) -> dict[str, Any]:
    """The failure classes of the failed episodes (``failure_class``; every class, zeros included), the step
    events of all episodes (total count and episodes with one), and successes by steps left of
    ``max_steps`` (0: succeeded on the last allowed step)."""
    classes = Counter(r["class"] for r in results if not r["success"])
    left = Counter(max_steps - r["length"] for r in results if r["success"])
    return {
        "failure_classes": {c: classes.get(c, 0) for c in FAILURE_CLASSES},
        "events": {e: sum(r["events"].get(e, 0) for r in results) for e in EVENTS},
        "episodes_with_event": {e: sum(bool(r["events"].get(e)) for r in results) for e in EVENTS},
        "success_by_steps_left": {k: left[k] for k in sorted(left, reverse=True)},
        "max_steps": max_steps,
    }


def format_result(result: dict[str, Any]) -> str:
    """A readable table of an ``evaluate`` result: success, failure classes, step events, steps left."""
    lo, hi = result["ci95"]
    failures = ", ".join(f"{k}: {v}" for k, v in sorted(result["failures"].items())) or "none"
    lines = [
        f"{result['task']} ({result['action_space']}), checkpoint step {result['step']}: success "
        f"{result['success_rate']:.3f} [95 % CI {lo:.3f}–{hi:.3f}] over {result['episodes']} episodes, "
        f"mean length {result['mean_length']:.2f} steps",
        f"env end reasons of the failures: {failures}",
        f"{'failure class':<16}{'episodes':>9}    {'step event':<14}{'count':>6}{'episodes':>9}",
    ]
    classes, events = list(result["failure_classes"].items()), list(result["events"].items())
    for k in range(max(len(classes), len(events))):
        row = f"{classes[k][0]:<16}{classes[k][1]:>9}" if k < len(classes) else " " * 25
        if k < len(events):
            name, count = events[k]
            row += f"    {name:<14}{count:>6}{result['episodes_with_event'][name]:>9}"
        lines.append(row)
    by_left = ", ".join(f"{k}: {v}" for k, v in result["success_by_steps_left"].items()) or "none"
    lines.append(f"successes by steps left (of {result['max_steps']}): {by_left}")
    lines.append(
        f"{result['seconds']:.1f} s, {result['steps_per_s']:.1f} env steps/s with {result['workers']} worker(s)"
    )
    return "\n".join(lines)
