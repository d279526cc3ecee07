"""Self-play options side by side at equal wall time, from one shared pretrained checkpoint.

    python bench/selfplay_ab.py --config deploy/configs/tasks/h4.yaml --pretrain-steps 1500 --transitions 5000
        --minutes 10 --episodes 50 --arm base= --arm stalled4=replay.stalled_priority=4
        --arm target25=learner.target_update=25,learner.weights_every=10

The config's task gets its expert data (``asrse3 expert``, cached in bench/out/), one pretraining of
``--pretrain-steps`` (``learner.pretrain.pretrain``, cached while the steps and data are the same) and a greedy
evaluation of it. Then every arm, one after another on the same machine, continues a copy of that run folder
with ``asrse3 train --minutes M`` and its own ``--set`` overrides (comma-separated in ``--arm NAME=K=V,K=V``),
and its final checkpoint is evaluated greedily on ``--episodes`` episodes of seeds never used in training.
So each arm gets the same start and the same wall time; what differs is what its updates and actors did.
Writes bench/out/selfplay_ab_<task>.json (every arm's summary, its successes per 100 self-play episodes, its
evaluation with failure classes) and prints a Markdown table.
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
from common.episodes import read_episodes
from common.rundir import RunDir
from learner.pretrain import pretrain

ROOT = Path(__file__).resolve().parents[1]


def _arm(text: str) -> tuple[str, list[str]]:
    name, _, sets = text.partition("=")
    if not name:
        raise argparse.ArgumentTypeError(
            f"--arm {text!r}: give NAME=KEY=VALUE[,KEY=VALUE] (or NAME= for none)"
        )
    return name, [s for s in sets.split(",") if s]


def _evaluate(cfg: Config, ckpt: Path, args: argparse.Namespace) -> dict:
    ev = evaluate(cfg, ckpt, episodes=args.episodes, workers=args.workers, seed=args.seed + 1000)
    keys = ("success_rate", "ci95", "successes", "failure_classes", "events", "mean_length", "seconds")
    return {k: ev[k] for k in keys if k in ev}


def _pretrained(cfg: Config, args: argparse.Namespace) -> tuple[Path, Path, dict]:
    """The expert dataset and the shared pretrained run folder (made unless cached), with its evaluation."""
    task, space = cfg.env.task, cfg.env.action_space
    expert = ensure_expert(
        OUT / f"expert_{task}_{space}_{args.transitions}.ds", args.transitions, args.seed, task, space
    )
    base = OUT / "selfplay_ab" / f"{task}-pretrained-{args.pretrain_steps}-{args.transitions}"
    marker = base / "pretrained.json"
    if marker.exists():
        return expert, base, json.loads(marker.read_text())
    if base.exists():
        shutil.rmtree(base)
    ckpt = RunDir(base).create().checkpoint
    start = time.monotonic()
    summary = pretrain(cfg, expert, args.pretrain_steps, ckpt)
    row = {"pretrain_s": time.monotonic() - start, "steps_per_s": summary["steps_per_s"]}
    row["greedy"] = _evaluate(cfg, ckpt, args)
    marker.write_text(json.dumps(row, indent=1))
    return expert, base, row


def _per_hundred(run_dir: Path) -> list[int]:
    success = read_episodes(RunDir(run_dir).episodes)["success"].astype(int)
    return [int(success[i : i + 100].sum()) for i in range(0, len(success), 100)]


def run_arm(name: str, sets: list[str], common: list[str], expert: Path, base: Path, args) -> dict:
    """Continue a copy of the pretrained folder with ``sets`` for ``--minutes``; its row."""
    run_dir = OUT / "selfplay_ab" / f"{load_config(args.config, common).env.task}-{name}"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    shutil.copytree(base, run_dir)
    cmd = [sys.executable, "-m", "common.cli", "train", "--config", args.config, "--expert", str(expert)]
    cmd += ["--run-dir", str(run_dir), "--minutes", str(args.minutes)]
    for s in [*common, *sets]:
        cmd += ["--set", s]
    print(f"arm {name}: {' '.join(cmd)}", flush=True)
    start = time.monotonic()
    subprocess.run(cmd, cwd=ROOT, check=True)
    train_s = time.monotonic() - start
    summary = json.loads(RunDir(run_dir).summary.read_text())
    cfg = load_config(args.config, [*common, *sets])
    greedy = _evaluate(cfg, RunDir(run_dir).checkpoint, args)
    print(f"arm {name}: greedy {greedy['success_rate']:.2f} {greedy['ci95']}", flush=True)
    return {
        "arm": name,
        "sets": sets,
        "train_s": train_s,
        "episodes": summary["episodes"],
        "success_in_run": summary["success_rate"],
        "per_100_episodes": _per_hundred(run_dir),
        "learner_step": summary["learner"]["step"],
        "samples_per_insert": summary["replay"]["samples_per_insert"],
        "actor_hold_s": summary["replay"]["actor_hold_s"],
        "learner_wait_s": summary["replay"]["learner_wait_s"],
        "greedy": greedy,
    }


def print_table(pre: dict, rows: list[dict], args: argparse.Namespace) -> None:
    def rate(ev: dict) -> str:
        return f"{ev['successes']}/{args.episodes} = {ev['success_rate']:.2f} ({ev['ci95'][0]:.2f}–{ev['ci95'][1]:.2f})"

    print(
        f"\nafter {args.pretrain_steps} pretraining steps ({pre['pretrain_s'] / 60:.1f} min): {rate(pre['greedy'])}"
    )
    print("| arm | overrides | self-play episodes (success in run) | successes per 100 episodes | learner step | greedy (95 % CI) | failure classes |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        fails = ", ".join(f"{k} {v}" for k, v in r["greedy"]["failure_classes"].items() if v)
        print(
            f"| {r['arm']} | {' '.join(r['sets']) or '–'} | {r['episodes']} ({r['success_in_run']:.2f}) | "
            f"{', '.join(map(str, r['per_100_episodes']))} | {r['learner_step']} | {rate(r['greedy'])} | {fails} |"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    ap.add_argument("--config", default=str(ROOT / "deploy/configs/tasks/h4.yaml"))
    ap.add_argument("--pretrain-steps", type=int, default=1500)
    ap.add_argument("--transitions", type=int, default=5000, help="expert transitions")
    ap.add_argument("--minutes", type=float, default=10.0, help="self-play wall time per arm")
    ap.add_argument("--episodes", type=int, default=50, help="greedy evaluation episodes per checkpoint")
    ap.add_argument("--workers", type=int, default=2, help="evaluation worker processes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--arm", type=_arm, action="append", required=True, metavar="NAME=KEY=VALUE[,...]")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override for every arm")
    args = ap.parse_args(argv)
    args.config = str(Path(args.config).resolve())  # asrse3 train runs from the repository root

    info = print_machine()
    common = [f"learner.pretrain_steps={args.pretrain_steps}", f"run.seed={args.seed}", *args.set]
    cfg = load_config(args.config, common)
    expert, base, pre = _pretrained(cfg, args)
    print(f"pretrained: {pre}", flush=True)
    path = OUT / f"selfplay_ab_{cfg.env.task}.json"
    rows = []
    for name, sets in args.arm:
        rows.append(run_arm(name, sets, common, expert, base, args))
        write_json(path, {"args": {**vars(args), "arm": args.arm}, "pretrained": pre, "arms": rows}, info)
    print_table(pre, rows, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
