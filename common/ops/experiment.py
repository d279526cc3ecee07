"""``asrse3 experiment NAME [--scale S] [--seeds ...]``: one of the paper's figures, end to end, in one command.

An experiment is a YAML under ``deploy/experiments/`` (docs/experiments.md): tasks, algorithms (each a run
config of ``deploy/configs/`` plus overrides), seeds, the self-play episode budget, pretraining steps, expert
size, evaluation episodes and the paper's numbers. Every (task, algorithm, seed) goes through the service:

1. ``asrse3 expert`` once per task and action space, when an algorithm learns from demonstrations;
2. ``asrse3 train --episodes N`` (replay, learner and actors as processes; its run folder keeps the
   per-episode records ``episodes.csv`` and the learner checkpoint), or, for an algorithm with
   ``selfplay: false`` (the paper's BC), ``asrse3 pretrain`` on the expert data alone for its steps;
3. ``asrse3 eval`` of the run's checkpoint (greedy success, 95 % interval).

Then it writes, in ``<out>`` (default ``runs/experiments/<name>``): ``<name>.png`` — success (moving average
over ``window`` self-play episodes) against episodes, mean and min–max spread over seeds, one panel a task —,
``table.md`` against the paper's numbers and ``results.json``. A finished run (its ``result.json``) is not run
again, so rerunning the command continues an interrupted experiment.

``--scale S`` (0 < S ≤ 1) multiplies the episode budget, the ε schedule, pretraining steps, expert size,
moving-average window and evaluation episodes by S and the network width too (never below ``min_width``), so
a CPU machine runs a reduced version; the default, 1, is the paper's experiment for a GPU host.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import textwrap
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from common.cli import command
from common.config import ConfigError, load_config
from common.episodes import moving_average, read_episodes
from common.rundir import RunDir

ROOT = Path(__file__).resolve().parents[2]  # the repository: the YAMLs name run configs relative to it
EXPERIMENTS_DIR = ROOT / "deploy" / "experiments"


@dataclass(frozen=True)
class Algorithm:
    name: str  # short id (run folder names, the paper's table keys)
    label: str  # legend text
    config: str  # run config file
    overrides: tuple[str, ...] = ()
    pretrain_steps: int | None = None  # this algorithm's own pretraining steps (else the experiment's)
    selfplay: bool = (
        True  # False: expert-only training (``asrse3 pretrain``), then evaluation (the paper's BC)
    )


@dataclass(frozen=True)
class Run:
    """One (task, algorithm, seed) with everything scaled: what ``asrse3 train`` is given."""

    task: str
    algorithm: Algorithm
    seed: int
    name: str
    overrides: tuple[str, ...]
    episodes: int  # self-play episodes; 0: no self-play phase (pretrain, then evaluate)
    expert: int  # expert transitions; 0: no demonstrations
    action_space: str
    pretrain_steps: int = 0


@dataclass
class Experiment:
    name: str
    title: str
    tasks: list[str]
    seeds: list[int]
    algorithms: list[Algorithm]
    episodes: int
    pretrain_steps: int
    expert_transitions: int
    eval_episodes: int
    window: int
    min_width: float
    paper: dict[str, Any] = field(default_factory=dict)


def _scaled(value: int, scale: float, least: int = 1) -> int:
    return 0 if value == 0 else max(least, int(round(value * scale)))


def load_experiment(name_or_path: str) -> Experiment:
    """The experiment ``deploy/experiments/<name>.yaml`` (or a YAML path); errors name the key."""
    path = Path(name_or_path)
    if not path.is_file():
        path = EXPERIMENTS_DIR / f"{name_or_path}.yaml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in EXPERIMENTS_DIR.glob("*.yaml")))
        raise ConfigError(f"no experiment '{name_or_path}' (known: {known})")
    data = yaml.safe_load(path.read_text()) or {}
    try:
        algorithms = [
            Algorithm(
                a["name"],
                a.get("label", a["name"]),
                str(ROOT / a["config"]),
                tuple(a.get("set", ())),
                a.get("pretrain_steps"),
                bool(a.get("selfplay", True)),
            )
            for a in data["algorithms"]
        ]
        return Experiment(
            name=path.stem,
            title=str(data["title"]),
            tasks=[str(t) for t in data["tasks"]],
            seeds=[int(s) for s in data["seeds"]],
            algorithms=algorithms,
            episodes=int(data["episodes"]),
            pretrain_steps=int(data.get("pretrain_steps", 0)),
            expert_transitions=int(data.get("expert_transitions", 0)),
            eval_episodes=int(data.get("eval_episodes", 100)),
            window=int(data.get("window", 1000)),
            min_width=float(data.get("min_width", 0.125)),
            paper=data.get("paper", {}),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"experiment '{path}': missing or malformed key {exc}") from exc


def plan(exp: Experiment, scale: float = 1.0, extra: Sequence[str] = ()) -> list[Run]:
    """Every run of ``exp`` at ``scale``, each with its effective overrides (checked by ``load_config``);
    ``extra`` overrides come last, for every run (e.g. a CPU recipe: ``model.size=compact``)."""
    if not 0 < scale <= 1:
        raise ConfigError(f"--scale must lie in (0, 1], got {scale}")
    runs = []
    for task in exp.tasks:
        for alg in exp.algorithms:
            base = load_config(alg.config, [*alg.overrides, *extra])
            pretrain = _scaled(
                exp.pretrain_steps if alg.pretrain_steps is None else alg.pretrain_steps, scale
            )
            if not alg.selfplay and not pretrain:
                raise ConfigError(
                    f"experiment '{exp.name}': {alg.name} has no self-play and no pretraining steps"
                )
            expert = (
                _scaled(exp.expert_transitions, scale, 200)
                if base.replay.expert_fraction > 0 or pretrain
                else 0
            )
            # the replay's training offset (replay.min_size) shrinks with the episode budget, never below a batch
            offset = _scaled(base.replay.min_size, scale, base.learner.batch_size)
            sets = [
                *alg.overrides,
                f"env.task={task}",
                f"learner.pretrain_steps={pretrain}",
                f"model.width={max(base.model.width * scale, exp.min_width)}",
                f"actor.epsilon_episodes={_scaled(base.actor.epsilon_episodes, scale)}",
                f"replay.min_size={offset}",
                f"run.success_window={_scaled(exp.window, scale)}",
                *extra,
            ]
            episodes = _scaled(exp.episodes, scale) if alg.selfplay else 0
            for seed in exp.seeds:
                name = f"{exp.name}-{task}-{alg.name}-s{seed}"
                overrides = (*sets, f"run.seed={seed}", f"run.name={name}")
                load_config(alg.config, list(overrides))
                runs.append(
                    Run(task, alg, seed, name, overrides, episodes, expert, base.env.action_space, pretrain)
                )
    return runs


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "common.cli", *args]


def _last_json(text: str) -> dict[str, Any]:
    lines = [ln for ln in text.splitlines() if ln.startswith("{")]
    if not lines:
        raise RuntimeError("the command printed no JSON result")
    return json.loads(lines[-1])


def _call(cmd: list[str], log: Path) -> str:
    """Run a CLI step with its output streamed into ``log`` (follow it with ``tail -f``); returns the output.
    A failure names the step and the log."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        start = f.tell()
        code = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode
    with log.open() as f:
        f.seek(start)
        output = f.read()
    if code != 0:
        raise RuntimeError(f"'{' '.join(cmd[3:5])}' failed (exit {code}); see {log}")
    return output


def expert_file(run: Run, out: Path, cfg_path: str) -> Path:
    """The expert dataset of ``run``'s task and action space, made once per experiment folder."""
    path = out / "data" / f"{run.task}-{run.action_space}-{run.expert}.expert"
    if not path.is_file():
        args = ["--config", cfg_path, "--set", f"env.task={run.task}", "--transitions", str(run.expert)]
        _call(
            _cli("expert", *args, "--workers", "1", "--seed", "0", "--out", str(path)),
            out / "logs" / "expert.log",
        )
    return path


def _train(run: Run, out: Path, log: Path, minutes: float, actors: int) -> dict[str, Any]:
    """``asrse3 train --episodes N``: pretraining (if any), then self-play through the service."""
    sets = [a for o in run.overrides for a in ("--set", o)]
    train = ["--config", run.algorithm.config, *sets, "--run-dir", str(out / "runs" / run.name)]
    train += ["--episodes", str(run.episodes)]
    if run.expert:
        train += ["--expert", str(expert_file(run, out, run.algorithm.config))]
    if minutes > 0:
        train += ["--minutes", str(minutes)]
    if actors > 0:
        train += ["--actors", str(actors)]
    return _last_json(_call(_cli("train", *train, "--json"), log))


def _pretrain_only(run: Run, out: Path, log: Path) -> dict[str, Any]:
    """No self-play phase (the paper's BC): ``asrse3 pretrain`` on the expert data for the run's steps into
    the run folder's checkpoint (an interrupted one is resumed), which ``asrse3 eval`` then tests."""
    ckpt = RunDir(out / "runs" / run.name).checkpoint
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    sets = [a for o in run.overrides for a in ("--set", o)]
    args = [
        "--config",
        run.algorithm.config,
        *sets,
        "--expert",
        str(expert_file(run, out, run.algorithm.config)),
    ]
    args += ["--steps", str(run.pretrain_steps), "--out", str(ckpt), *(["--resume"] if ckpt.exists() else [])]
    _last_json(_call(_cli("pretrain", *args, "--json"), log))
    return {"episodes": 0}


def execute(
    run: Run, exp: Experiment, out: Path, scale: float, minutes: float, actors: int
) -> dict[str, Any]:
    """Train, then evaluate one run; its ``result.json`` (also returned) marks it done."""
    run_dir = out / "runs" / run.name
    result_path = run_dir / "result.json"
    if result_path.is_file():
        return json.loads(result_path.read_text())
    log, t0 = out / "logs" / f"{run.name}.log", time.monotonic()
    if run.episodes:
        summary = _train(run, out, log, minutes, actors)
    else:
        summary = _pretrain_only(run, out, log)
    train_s = time.monotonic() - t0
    episodes = _scaled(exp.eval_episodes, scale, 10)
    ev = ["--checkpoint", str(RunDir(run_dir).checkpoint), "--task", run.task, "--episodes", str(episodes)]
    evaluation = _last_json(_call(_cli("eval", *ev, "--seed", str(10_000 + run.seed), "--json"), log))
    result = {
        "task": run.task,
        "algorithm": run.algorithm.name,
        "seed": run.seed,
        "episodes": summary.get("episodes", 0),
        "train_s": round(train_s, 1),
        "eval": evaluation,
    }
    result_path.write_text(json.dumps(result, indent=1))
    return result


def curves(out: Path, runs: list[Run], window: int) -> dict[tuple[str, str], np.ndarray]:
    """(task, algorithm) → (seeds, episodes) moving-average success, cut to the shortest seed's length."""
    grouped: dict[tuple[str, str], list[np.ndarray]] = {}
    for run in runs:
        path = RunDir(out / "runs" / run.name).episodes
        if path.is_file():
            success = read_episodes(path)["success"]
            if len(success):
                grouped.setdefault((run.task, run.algorithm.name), []).append(moving_average(success, window))
    return {k: np.stack([c[: min(map(len, v))] for c in v]) for k, v in grouped.items()}


def plot(exp: Experiment, data: dict[tuple[str, str], np.ndarray], path: Path, window: int) -> None:
    """The paper-style figure: one panel a task, mean over seeds with the min–max band, per algorithm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(exp.tasks), figsize=(4.2 * len(exp.tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], exp.tasks, strict=True):
        for alg in exp.algorithms:
            c = data.get((task, alg.name))
            if c is None:
                continue
            x = np.arange(1, c.shape[1] + 1)
            ax.plot(x, c.mean(axis=0), label=f"{alg.label} ({len(c)} seed{'s' if len(c) > 1 else ''})")
            ax.fill_between(x, c.min(axis=0), c.max(axis=0), alpha=0.2)
        ax.set(
            title=task.upper(),
            xlabel="self-play episodes",
            ylabel=f"success (moving avg {window})",
            ylim=(-0.02, 1.02),
        )
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        else:  # e.g. only expert-only arms: their evaluations are in the table, not on a curve
            ax.text(0.5, 0.5, "no self-play episodes", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle(textwrap.fill(exp.title, 55 * len(exp.tasks)), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table(exp: Experiment, data: dict[tuple[str, str], np.ndarray], results: list[dict[str, Any]]) -> str:
    """Markdown: final moving-average success (mean ± std over seeds), greedy eval, the paper's value."""
    values, notes = exp.paper.get("values", {}), exp.paper.get("notes", {})
    lines = [
        f"{exp.title}",
        "",
        f"Paper: {exp.paper.get('source', '-')}",
        "",
        "| task | algorithm | seeds | episodes | final success (moving avg) | greedy eval | paper | train min |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for task in exp.tasks:
        for alg in exp.algorithms:
            mine = [r for r in results if r["task"] == task and r["algorithm"] == alg.name]
            c = data.get((task, alg.name))
            final = f"{c[:, -1].mean():.3f} ± {c[:, -1].std():.3f}" if c is not None else "-"
            ev = f"{np.mean([r['eval']['success_rate'] for r in mine]):.3f}" if mine else "-"
            ref = values.get(alg.name, {}).get(task, notes.get(alg.name, {}).get(task, "-"))
            eps = int(np.mean([r["episodes"] for r in mine])) if mine else 0
            minutes = f"{np.mean([r['train_s'] for r in mine]) / 60:.1f}" if mine else "-"
            lines.append(
                f"| {task} | {alg.label} | {len(mine)} | {eps} | {final} | {ev} | {ref} | {minutes} |"
            )
    return "\n".join(lines) + "\n"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        allow_abbrev=False, prog="asrse3 experiment", description="run one of the paper's experiments"
    )
    p.add_argument("name", help="experiment name (deploy/experiments/NAME.yaml) or a YAML path")
    p.add_argument("--scale", type=float, default=1.0, help="fraction of the paper's size (0 < S <= 1)")
    p.add_argument("--seeds", type=int, nargs="+", help="seeds to run (default: the experiment's)")
    p.add_argument("--tasks", nargs="+", help="a subset of the experiment's tasks")
    p.add_argument("--algorithms", nargs="+", help="a subset of the experiment's algorithm names")
    p.add_argument("--minutes", type=float, default=0.0, help="wall-time cap of each training run (0: none)")
    p.add_argument("--actors", type=int, default=0, help="actor processes per run (default: the config's)")
    p.add_argument("--out", help="output folder (default runs/experiments/NAME)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override for every run, repeatable (after the experiment's own)",
    )
    p.add_argument("--plan", action="store_true", help="print the runs and their overrides, run nothing")
    return p


def _select(exp: Experiment, args: argparse.Namespace) -> Experiment:
    names = {a.name for a in exp.algorithms}
    for what, chosen, known in (("task", args.tasks, exp.tasks), ("algorithm", args.algorithms, names)):
        unknown = sorted(set(chosen or ()) - set(known))
        if unknown:
            raise ConfigError(
                f"unknown {what} {unknown} for experiment '{exp.name}' (known: {sorted(known)})"
            )
    exp.tasks = [t for t in exp.tasks if not args.tasks or t in args.tasks]
    exp.algorithms = [a for a in exp.algorithms if not args.algorithms or a.name in args.algorithms]
    exp.seeds = args.seeds or exp.seeds
    return exp


def report(exp: Experiment, runs: list[Run], results: list[dict[str, Any]], out: Path, scale: float) -> Path:
    """Write the figure, ``table.md`` and ``results.json``; returns the figure's path."""
    window = _scaled(exp.window, scale)
    data = curves(out, runs, window)
    figure = out / f"{exp.name}.png"
    plot(exp, data, figure, window)
    (out / "table.md").write_text(table(exp, data, results))
    (out / "results.json").write_text(
        json.dumps({"experiment": exp.name, "scale": scale, "runs": results}, indent=1)
    )
    return figure


@command("asrse3 experiment")
def experiment_main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    exp = _select(load_experiment(args.name), args)
    runs = plan(exp, args.scale, extra=args.overrides)
    out = Path(args.out or f"runs/experiments/{exp.name}")
    if args.plan:
        for run in runs:
            phase = f"episodes {run.episodes}" if run.episodes else "expert-only, then eval"
            print(
                f"{run.name}: {phase}, pretrain {run.pretrain_steps}, expert {run.expert}, {' '.join(run.overrides)}"
            )
        return 0
    results, failed, t0 = [], [], time.monotonic()
    for i, run in enumerate(runs):
        print(f"[{i + 1}/{len(runs)}] {run.name} ({run.episodes} episodes) ...", flush=True)
        try:
            results.append(execute(run, exp, out, args.scale, args.minutes, args.actors))
            outcome = f"eval success {results[-1]['eval']['success_rate']:.3f}"
        except RuntimeError as exc:  # one failed run must not cost the others: reported, the rest go on
            failed.append(run.name)
            outcome = f"FAILED: {exc}"
        done = time.monotonic() - t0
        eta = done / (i + 1) * (len(runs) - i - 1)
        print(f"  {outcome}; {done / 60:.1f} min so far, ETA {eta / 60:.1f} min", flush=True)
    figure = report(exp, runs, results, out, args.scale)
    print((out / "table.md").read_text())
    print(f"figure {figure}, table {out / 'table.md'}, results {out / 'results.json'}")
    if failed:
        print(
            f"{len(failed)} runs failed (rerun the command to retry them): {', '.join(failed)}",
            file=sys.stderr,
        )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(experiment_main())
