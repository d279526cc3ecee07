"""Reduced SDQfD on CPU: greedy success after pretraining and after self-play, with wall time, per task.

    python bench/reduced_sdqfd.py [--tasks 4s h4 imh2] [--pretrain-steps 1500] [--minutes 10]
                                  [--transitions 2000] [--episodes 50] [--actors 1] [--set KEY=VALUE ...]

The default run's recipe (deploy/configs/default.yaml: compact net at width 0.25, lr 1e-3, SDQfD) on other
tasks, in the paper's order: ``asrse3 expert`` makes the task's expert dataset (cached in bench/out/), the
learner pretrains on it for ``--pretrain-steps`` (``learner.pretrain.pretrain``, the code of ``asrse3
pretrain``) into a run folder's checkpoint, ``actor.evaluate.evaluate`` plays ``--episodes`` greedy
episodes, then ``asrse3 train`` continues that run folder — the learner resumes past its pretraining, so
self-play starts at once — for ``--minutes`` of wall time, and the final checkpoint is evaluated the same
way. Writes bench/out/reduced_sdqfd_<action space>.json (rerunning skips a task already measured with the
same pretraining steps and expert size) and prints a table; ``--set env.action_space=6dof`` runs the 6-DOF
version (ramp tasks: ``--tasks ramp-imh2``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from pretrain_2s import ensure_expert
from report import OUT, print_machine, write_json

from actor.evaluate import evaluate
from common.config import Config, load_config
from common.rundir import RunDir
from learner.pretrain import pretrain

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "deploy/configs/default.yaml"


def _eval_row(cfg: Config, ckpt: Path, args: argparse.Namespace) -> dict:
    ev = evaluate(cfg, ckpt, episodes=args.episodes, workers=args.workers, seed=args.seed + 1000)
    return {k: ev[k] for k in ("success_rate", "ci95", "mean_length", "failures", "seconds")}


def _self_play(task: str, sets: list[str], expert: Path, run_dir: Path, args: argparse.Namespace) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "common.cli",
        "train",
        "--config",
        str(DEFAULT_CONFIG),
        "--expert",
        str(expert),
    ]
    cmd += ["--run-dir", str(run_dir), "--minutes", str(args.minutes), "--actors", str(args.actors)]
    for setting in sets:
        cmd += ["--set", setting]
    print(f"{task}: self-play for {args.minutes} min: {' '.join(cmd)}", flush=True)
    subprocess.run(cmd, cwd=ROOT, check=True)
    return json.loads(RunDir(run_dir).summary.read_text())


def _settings(task: str, args: argparse.Namespace) -> list[str]:
    sets = [f"env.task={task}", f"learner.pretrain_steps={args.pretrain_steps}", f"run.name=reduced-{task}"]
    return [*sets, f"run.seed={args.seed}", *args.set]


def run_task(task: str, args: argparse.Namespace) -> dict:
    """Expert data, pretraining and its evaluation, self-play and its evaluation for one task: its row."""
    sets = _settings(task, args)
    cfg = load_config(str(DEFAULT_CONFIG), sets)
    space = cfg.env.action_space
    expert = ensure_expert(
        OUT / f"expert_{task}_{space}_{args.transitions}.ds", args.transitions, args.seed, task, space
    )
    run_dir = OUT / "reduced_sdqfd" / f"{task}-{space}"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    ckpt = RunDir(run_dir).create().checkpoint
    start = time.monotonic()
    summary = pretrain(cfg, expert, args.pretrain_steps, ckpt)
    pretrain_s = time.monotonic() - start
    after_pretrain = _eval_row(cfg, ckpt, args)
    print(f"{task}: after {args.pretrain_steps} pretraining steps: {after_pretrain}", flush=True)
    start = time.monotonic()
    train = _self_play(task, sets, expert, run_dir, args)
    selfplay_s = time.monotonic() - start
    after_selfplay = _eval_row(cfg, ckpt, args)
    print(f"{task}: after self-play: {after_selfplay}", flush=True)
    return {
        "task": task,
        "action_space": space,
        "pretrain_steps": args.pretrain_steps,
        "transitions": args.transitions,
        "pretrain_s": pretrain_s,
        "pretrain_steps_per_s": summary["steps_per_s"],
        "after_pretrain": after_pretrain,
        "selfplay_s": selfplay_s,
        "selfplay_episodes": train["episodes"],
        "selfplay_success": train["success_rate"],
        "actor_hold_s": train["replay"]["actor_hold_s"],
        "learner_wait_s": train["replay"]["learner_wait_s"],
        "learner_step": train["learner"]["step"],
        "samples_per_insert": train["replay"]["samples_per_insert"],
        "after_selfplay": after_selfplay,
        "wall_s": pretrain_s + after_pretrain["seconds"] + selfplay_s + after_selfplay["seconds"],
    }


def _same_recipe(row: dict, task: str, args: argparse.Namespace) -> bool:
    """Whether ``row`` already measured ``task`` with this command's pretraining steps and expert size."""
    done = (row["task"], row["pretrain_steps"], row.get("transitions", 2000))
    return done == (task, args.pretrain_steps, args.transitions)


def print_table(rows: list[dict]) -> None:
    """The rows as the Markdown table the README quotes."""

    def rate(ev: dict) -> str:
        return f"{ev['success_rate']:.2f} ({ev['ci95'][0]:.2f}–{ev['ci95'][1]:.2f})"

    print(
        "| task | expert transitions | pretraining (steps, min) | greedy after pretraining (95 % CI) | self-play (episodes, min, "
        "learner step) | greedy after self-play (95 % CI) | samples/insert | wall (min) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['task']} | {r.get('transitions', 2000)} | {r['pretrain_steps']}, {r['pretrain_s'] / 60:.1f} | {rate(r['after_pretrain'])} | "
            f"{r['selfplay_episodes']}, {r['selfplay_s'] / 60:.1f}, {r['learner_step']} | "
            f"{rate(r['after_selfplay'])} | {r['samples_per_insert']:.2f} | {r['wall_s'] / 60:.1f} |"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["4s", "h4", "imh2"])
    ap.add_argument("--pretrain-steps", type=int, default=1500)
    ap.add_argument("--minutes", type=float, default=10.0, help="self-play wall time per task")
    ap.add_argument("--transitions", type=int, default=2000, help="expert transitions per task")
    ap.add_argument("--episodes", type=int, default=50, help="greedy evaluation episodes")
    ap.add_argument("--actors", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2, help="evaluation worker processes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    args = ap.parse_args(argv)

    info = print_machine()
    space = load_config(str(DEFAULT_CONFIG), _settings(args.tasks[0], args)).env.action_space
    result_path = OUT / f"reduced_sdqfd_{space}.json"
    rows = json.loads(result_path.read_text())["rows"] if result_path.exists() else []
    for task in args.tasks:
        if any(_same_recipe(r, task, args) for r in rows):
            continue
        rows.append(run_task(task, args))
        write_json(result_path, {"args": vars(args), "rows": rows}, info)
    print_table(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
