"""Greedy evaluations during ``asrse3 train``: a few episodes of the learner's checkpoint without exploration,
on the evaluation seeds (``actor.evaluate.eval_seed``: a stream apart from the actors'), so a run shows what
it learned, not only its ε-greedy self-play success.

The supervisor starts one when the learner reports that pretraining ended (the learner writes its checkpoint
at that step) and one after the roles stopped (the final checkpoint). Each is ``asrse3 eval --json`` as a
subprocess at a low priority (``EVAL_NICE``), one episode worker, one torch thread, so it takes a share of a
core from the actors, not from the learner. Each result becomes one line of ``<run>/evals.jsonl`` (appended
across continued runs), which ``summary.json``, the progress line, ``asrse3 status`` and ``success.png`` read.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from common.rundir import RunDir

EVAL_NICE = 15  # below the actors' ACTOR_NICE: the learner, then the actors, then this
EVAL_SEED = 1  # asrse3 eval --seed: the held-out scenes (eval_seed(1, k)); the actors never play them
END_TIMEOUT_S = 180.0  # the end-of-run evaluation's bound (5 episodes of 2s take ~20 s on 2 busy cores)
AFTER_PRETRAINING, AT_THE_END = "after pretraining", "end of run"


def read_evals(path: str | Path) -> list[dict[str, Any]]:
    """The records of ``evals.jsonl`` in order ([] when there is none; a torn last line is skipped)."""
    try:
        text = Path(path).read_text()
    except OSError:
        return []
    out = []
    for line in text.splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def eval_text(record: dict[str, Any]) -> str:
    """One evaluation as the progress line and ``asrse3 status`` show it: ``3/5 at step 300``."""
    return f"{record['successes']}/{record['n']} at step {record['step']}"


class GreedyEvals:
    """The run's greedy evaluations: at most one ``asrse3 eval`` subprocess at a time."""

    def __init__(self, run_dir: RunDir, episodes: int, nice: int = EVAL_NICE) -> None:
        self.run_dir, self.episodes, self.nice = run_dir, episodes, nice
        self.proc: subprocess.Popen | None = None
        self.pending: dict[str, Any] = {}
        self.done: list[dict[str, Any]] = []  # this invocation's records

    @property
    def running(self) -> bool:
        return self.proc is not None

    def start(self, label: str, selfplay_episodes: int) -> bool:
        """Start evaluating the current checkpoint as ``label``; False when evaluations are off, one is still
        running or there is no checkpoint."""
        if self.episodes < 1 or self.proc is not None or not self.run_dir.checkpoint.is_file():
            return False
        cmd = [
            sys.executable, "-m", "common.cli", "eval", "--checkpoint", str(self.run_dir.checkpoint),
            "--episodes", str(self.episodes), "--seed", str(EVAL_SEED), "--workers", "1", "--json",
        ]  # fmt: skip
        log = self.run_dir.log("eval")
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "ab") as err:
            err.write(f"\n=== greedy evaluation '{label}' at {time.ctime()} ===\n".encode())
            err.flush()
            env = {**os.environ, "OMP_NUM_THREADS": "1"}
            self.proc = subprocess.Popen(
                cmd, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL, env=env,
                start_new_session=True, preexec_fn=lambda: os.nice(self.nice),
            )  # fmt: skip
        self.pending = {"label": label, "episodes": selfplay_episodes, "wall_time": time.time()}
        return True

    def poll(self, timeout: float | None = None) -> dict[str, Any] | None:
        """The finished evaluation's record (also appended to ``evals.jsonl``), else None; with ``timeout``,
        wait that long for it and kill it past that."""
        if self.proc is None:
            return None
        if timeout is not None:
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.poll() is None:
            return None
        out, proc, self.proc = self.proc.stdout.read(), self.proc, None
        proc.stdout.close()
        try:
            result = json.loads(out.decode().strip().splitlines()[-1])
        except (ValueError, IndexError):
            print(
                f"asrse3 train: a greedy evaluation failed; see {self.run_dir.log('eval')}", file=sys.stderr
            )
            return None
        record = self.pending | {
            "step": result["step"],
            "n": result["episodes"],
            "successes": result["successes"],
            "success_rate": result["success_rate"],
            "mean_length": result["mean_length"],
            "seconds": round(result["seconds"], 1),
        }
        with open(self.run_dir.evals, "a") as f:
            f.write(json.dumps(record) + "\n")
        self.done.append(record)
        return record

    def close(self) -> None:
        """Kill an evaluation still running (the run was interrupted)."""
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            self.proc.stdout.close()
            self.proc = None
