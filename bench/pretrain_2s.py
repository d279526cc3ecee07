"""Pretraining on 2s expert data on CPU (compact net): greedy success after 1k, 2k, 5k steps, with wall time.

    python bench/pretrain_2s.py [--transitions 10000] [--milestones 1000 2000 5000] [--episodes 100]
                                [--workers 2] [--set model.width=0.25 ...] [--expert FILE]

Generates the expert dataset with ``asrse3 expert --task 2s`` unless ``--expert`` is given (cached in
bench/out/expert_2s_<n>.ds; rerunning resumes an interrupted generation), pretrains with
``learner.pretrain.pretrain`` (the code behind ``asrse3 pretrain``) up to each milestone, resuming from the
previous one, and evaluates each milestone checkpoint greedily with ``actor.evaluate.evaluate`` over
``--episodes`` episodes. Writes bench/out/pretrain_2s.json, bench/out/pretrain_2s.png (success vs steps and
vs wall time) and prints a table with the machine and versions. The default compact net (width 1) trains
at well under 1 step/s on 2 CPU cores, so 5k steps take hours there; ``--set model.width=0.25`` is the quick
variant. Interrupting keeps the last milestone's checkpoint and JSON; a rerun continues from it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from report import OUT, print_machine, write_json

from common.config import Config, load_config
from common.dataset import scan_dataset
from learner.checkpoint import read_header
from learner.pretrain import pretrain


def ensure_expert(path: Path, transitions: int, seed: int, task: str = "2s", space: str = "xyt") -> Path:
    """``path``, made (or completed) by ``asrse3 expert`` with ``transitions`` of ``task`` in the action space
    ``space`` unless it holds them already."""
    if path.exists():
        scan = scan_dataset(path)
        if scan.rows >= transitions and scan.torn is None:
            return path
    cmd = [sys.executable, "-m", "common.cli", "expert", "--task", task, "--transitions", str(transitions)]
    cmd += ["--action-space", space, "--seed", str(seed), "--workers", "2", "--out", str(path)]
    print("generating expert data:", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    return path


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    steps = [r["step"] for r in rows]
    rate = [r["success_rate"] for r in rows]
    lo = [r["success_rate"] - r["ci95"][0] for r in rows]
    hi = [r["ci95"][1] - r["success_rate"] for r in rows]
    for ax, x, label in (
        (axes[0], steps, "pretraining steps"),
        (axes[1], [r["wall_s"] / 60 for r in rows], "wall time (min)"),
    ):
        ax.errorbar(x, rate, yerr=[lo, hi], marker="o", capsize=3)
        ax.set_xlabel(label)
        ax.set_ylabel("greedy success rate (95 % CI)")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def train_to(
    cfg: Config, expert: Path, milestone: int, work: Path, wall: float, args: argparse.Namespace
) -> dict | None:
    """Pretrain ``work/live.ckpt`` on to ``milestone`` steps, keep a copy and evaluate it greedily: the table
    row, or None when pretraining was interrupted."""
    from actor.evaluate import evaluate

    live = work / "live.ckpt"
    resume = live.exists() and read_header(live).counters["step"] <= milestone
    start = time.monotonic()
    summary = pretrain(cfg, expert, milestone, live, resume=resume)
    wall += time.monotonic() - start
    if summary["interrupted"]:
        return None
    ckpt = work / f"step_{milestone}.ckpt"
    shutil.copyfile(live, ckpt)
    ev = evaluate(cfg, ckpt, task="2s", episodes=args.episodes, workers=args.workers, seed=args.seed)
    return {
        "step": milestone,
        "wall_s": wall,
        "steps_per_s": summary["steps_per_s"],
        "success_rate": ev["success_rate"],
        "ci95": ev["ci95"],
        "mean_length": ev["mean_length"],
        "failures": ev["failures"],
        "eval_seconds": ev["seconds"],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--expert", type=Path, help="existing 2s expert dataset (default: generate one)")
    ap.add_argument("--transitions", type=int, default=10_000, help="expert transitions to generate")
    ap.add_argument("--milestones", type=int, nargs="+", default=[1000, 2000, 5000])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2, help="evaluation worker processes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    args = ap.parse_args(argv)

    info = print_machine()
    cfg = load_config(None, ["env.task=2s", "model.size=compact", f"run.seed={args.seed}", *args.set])
    expert = args.expert or ensure_expert(
        OUT / f"expert_2s_{args.transitions}.ds", args.transitions, args.seed
    )
    work = OUT / "pretrain_2s"
    work.mkdir(exist_ok=True)
    live = work / "live.ckpt"
    result_path = OUT / "pretrain_2s.json"
    rows: list[dict] = []
    wall = 0.0
    if live.exists() and result_path.exists():  # continue an interrupted benchmark
        previous = json.loads(result_path.read_text())
        rows, wall = previous["rows"], previous["rows"][-1]["wall_s"] if previous["rows"] else 0.0
    for milestone in sorted(args.milestones):
        if any(r["step"] == milestone for r in rows):
            continue
        row = train_to(cfg, expert, milestone, work, wall, args)
        if row is None:
            print("interrupted; rerun to continue", file=sys.stderr)
            return 130
        rows.append(row)
        wall = row["wall_s"]
        print(
            f"step {milestone}: success {row['success_rate']:.2f} [{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}] "
            f"after {wall / 60:.1f} min of training ({row['steps_per_s']:.2f} steps/s)",
            flush=True,
        )
        report = {
            "config": {
                "model": cfg.to_dict()["model"],
                "learner": cfg.to_dict()["learner"],
                "overrides": args.set,
            },
            "expert": str(expert),
            "episodes": args.episodes,
            "rows": rows,
        }
        write_json(result_path, report, info)
        title = f"2s pretraining, compact width {cfg.model.width}, lr {cfg.learner.lr}, batch {cfg.learner.batch_size}"
        plot(rows, OUT / "pretrain_2s.png", title)

    print_table(rows)
    return 0


def print_table(rows: list[dict]) -> None:
    """The rows as the Markdown table the README quotes."""
    print("| steps | wall (min) | steps/s | greedy success (95 % CI) | mean length |")
    print("|---:|---:|---:|---|---:|")
    for r in rows:
        print(
            f"| {r['step']} | {r['wall_s'] / 60:.1f} | {r['steps_per_s']:.2f} | "
            f"{r['success_rate']:.2f} ({r['ci95'][0]:.2f}–{r['ci95'][1]:.2f}) | {r['mean_length']:.2f} |"
        )


if __name__ == "__main__":
    sys.exit(main())
